//! The server's one error type, mapped to gRPC codes and HTTP statuses here
//! and nowhere else; every mapping also counts the error by code.

use axum::http::StatusCode;
use axum::response::{IntoResponse, Response};
use rth_models::ModelError;

#[derive(Debug, thiserror::Error)]
pub enum ServeError {
    #[error("{field}: {message}")]
    InvalidArgument {
        field: &'static str,
        message: String,
    },
    #[error("{0}")]
    NotFound(String),
    #[error("missing or invalid bearer token")]
    Unauthenticated,
    #[error("the server is overloaded: this step would wait past its deadline or --max-queue-wait-ms; retry after {retry_after_ms} ms")]
    Overloaded { retry_after_ms: u64 },
    #[error("the server holds its most sessions ({0}, --max-sessions); an idle one expires after --session-idle-secs")]
    TooManySessions(usize),
    #[error("the request's deadline passed before the model could run it")]
    DeadlineExceeded,
    #[error("{0}")]
    Unavailable(String),
    #[error("unsupported content type: {0}")]
    UnsupportedMediaType(String),
    #[error("request body too large: {0}")]
    PayloadTooLarge(String),
    #[error("{0}")]
    RequestTimeout(String),
    #[error("internal error: {0}")]
    Internal(String),
}

/// Every value of the `code` label of `rth_errors_total`.
pub const CODE_NAMES: &[&str] = &[
    "invalid_argument",
    "not_found",
    "unauthenticated",
    "resource_exhausted",
    "deadline_exceeded",
    "unavailable",
    "unsupported_media_type",
    "payload_too_large",
    "request_timeout",
    "internal",
];

impl ServeError {
    pub fn invalid(field: &'static str, message: impl Into<String>) -> Self {
        ServeError::InvalidArgument {
            field,
            message: message.into(),
        }
    }

    /// A model-library error about a request's input, attributed to `field`.
    pub fn from_model(field: &'static str, e: ModelError) -> Self {
        match e {
            ModelError::InvalidAction(m)
            | ModelError::InvalidFrame(m)
            | ModelError::InvalidPrompt(m) => ServeError::invalid(field, m),
            e @ ModelError::InvalidMotion { .. } => ServeError::invalid(field, e.to_string()),
            other => ServeError::Internal(other.to_string()),
        }
    }

    pub fn code_name(&self) -> &'static str {
        match self {
            ServeError::InvalidArgument { .. } => "invalid_argument",
            ServeError::NotFound(_) => "not_found",
            ServeError::Unauthenticated => "unauthenticated",
            ServeError::Overloaded { .. } | ServeError::TooManySessions(_) => "resource_exhausted",
            ServeError::DeadlineExceeded => "deadline_exceeded",
            ServeError::Unavailable(_) => "unavailable",
            ServeError::UnsupportedMediaType(_) => "unsupported_media_type",
            ServeError::PayloadTooLarge(_) => "payload_too_large",
            ServeError::RequestTimeout(_) => "request_timeout",
            ServeError::Internal(_) => "internal",
        }
    }

    pub(crate) fn count(&self) {
        metrics::counter!(crate::metrics::ERRORS, "code" => self.code_name()).increment(1);
    }
}

impl From<ServeError> for tonic::Status {
    fn from(e: ServeError) -> Self {
        e.count();
        let message = e.to_string();
        match e {
            ServeError::InvalidArgument { .. } | ServeError::UnsupportedMediaType(_) => {
                tonic::Status::invalid_argument(message)
            }
            ServeError::NotFound(_) => tonic::Status::not_found(message),
            ServeError::PayloadTooLarge(_) => tonic::Status::out_of_range(message),
            ServeError::Unauthenticated => tonic::Status::unauthenticated(message),
            ServeError::Overloaded { retry_after_ms } => {
                let mut status = tonic::Status::resource_exhausted(message);
                if let Ok(v) = retry_after_ms.to_string().parse() {
                    status.metadata_mut().insert("retry-after-ms", v);
                }
                status
            }
            ServeError::TooManySessions(_) => tonic::Status::resource_exhausted(message),
            ServeError::DeadlineExceeded | ServeError::RequestTimeout(_) => {
                tonic::Status::deadline_exceeded(message)
            }
            ServeError::Unavailable(_) => tonic::Status::unavailable(message),
            ServeError::Internal(_) => tonic::Status::internal(message),
        }
    }
}

impl IntoResponse for ServeError {
    fn into_response(self) -> Response {
        self.count();
        let status = match &self {
            ServeError::InvalidArgument { .. } => StatusCode::BAD_REQUEST,
            ServeError::NotFound(_) => StatusCode::NOT_FOUND,
            ServeError::Unauthenticated => StatusCode::UNAUTHORIZED,
            ServeError::Overloaded { .. } | ServeError::TooManySessions(_) => {
                StatusCode::TOO_MANY_REQUESTS
            }
            ServeError::DeadlineExceeded => StatusCode::GATEWAY_TIMEOUT,
            ServeError::Unavailable(_) => StatusCode::SERVICE_UNAVAILABLE,
            ServeError::UnsupportedMediaType(_) => StatusCode::UNSUPPORTED_MEDIA_TYPE,
            ServeError::PayloadTooLarge(_) => StatusCode::PAYLOAD_TOO_LARGE,
            ServeError::RequestTimeout(_) => StatusCode::REQUEST_TIMEOUT,
            ServeError::Internal(_) => StatusCode::INTERNAL_SERVER_ERROR,
        };
        let field = match &self {
            ServeError::InvalidArgument { field, .. } => Some(*field),
            _ => None,
        };
        let body = serde_json::json!({
            "error": { "code": self.code_name(), "message": self.to_string(), "field": field }
        });
        let mut response = (status, axum::Json(body)).into_response();
        if let ServeError::Unauthenticated = self {
            response.headers_mut().insert(
                axum::http::header::WWW_AUTHENTICATE,
                axum::http::HeaderValue::from_static("Bearer"),
            );
        }
        if let ServeError::Overloaded { retry_after_ms } = self {
            let secs = retry_after_ms.div_ceil(1000).max(1);
            if let Ok(v) = secs.to_string().parse() {
                response.headers_mut().insert("retry-after", v);
            }
        }
        response
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_error_code_is_registered_at_start_up() {
        let errors = [
            ServeError::invalid("task", "x"),
            ServeError::NotFound("x".into()),
            ServeError::Unauthenticated,
            ServeError::Overloaded { retry_after_ms: 1 },
            ServeError::DeadlineExceeded,
            ServeError::Unavailable("x".into()),
            ServeError::UnsupportedMediaType("x".into()),
            ServeError::PayloadTooLarge("x".into()),
            ServeError::RequestTimeout("x".into()),
            ServeError::Internal("x".into()),
        ];
        let names: Vec<&str> = errors.iter().map(ServeError::code_name).collect();
        assert_eq!(names, CODE_NAMES);
    }
}
