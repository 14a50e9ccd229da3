//! Answers the gRPC protocol errors that tonic reports as `INTERNAL` (or
//! not at all) with the code the client's mistake deserves, before the
//! service sees the request, and counts them in `rth_errors_total` with the
//! service's own errors:
//!
//! - a request whose content type is not `application/grpc…` gets HTTP 415,
//!   as the gRPC HTTP/2 protocol asks of servers (tonic would try to read it
//!   as gRPC frames and answer `INTERNAL`);
//! - a request that does not decode (garbage or truncated protobuf, a
//!   non-UTF-8 string, a wrong wire type) comes from tonic as `INTERNAL`;
//!   it becomes `INVALID_ARGUMENT` with prost's message, which names the field;
//! - a message whose compressed flag is set while the request names no
//!   `grpc-encoding`, or whose flag byte is neither 0 nor 1, comes as
//!   `INTERNAL` (gRPC's compression spec says so); it is the client's
//!   mistake, so it becomes `INVALID_ARGUMENT` naming the flag;
//! - a message over `--max-body-bytes` comes as `OUT_OF_RANGE`; it becomes
//!   `RESOURCE_EXHAUSTED` (what the gRPC spec asks of servers) naming the flag.
//!
//! An unknown method stays tonic's `UNIMPLEMENTED`.

use std::pin::Pin;
use std::task::{Context, Poll};

use axum::http::{header, HeaderMap, HeaderValue, Request, Response, StatusCode};
use http_body::Frame;
use tonic::Code;

use crate::metrics::ERRORS;

/// Applies [`GrpcErrorMapping`] to every gRPC service.
#[derive(Clone, Copy, Default)]
pub struct GrpcErrorLayer;

impl<S> tower::Layer<S> for GrpcErrorLayer {
    type Service = GrpcErrorMapping<S>;

    fn layer(&self, inner: S) -> Self::Service {
        GrpcErrorMapping { inner }
    }
}

#[derive(Clone)]
pub struct GrpcErrorMapping<S> {
    inner: S,
}

impl<S, ReqBody, ResBody> tower::Service<Request<ReqBody>> for GrpcErrorMapping<S>
where
    S: tower::Service<Request<ReqBody>, Response = Response<ResBody>>,
    S::Future: Send + 'static,
    ReqBody: http_body::Body + Send + 'static,
    ResBody: Default,
{
    type Response = Response<RemappedTrailers<ResBody>>;
    type Error = S::Error;
    type Future =
        Pin<Box<dyn std::future::Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: Request<ReqBody>) -> Self::Future {
        if !is_grpc(request.headers()) {
            metrics::counter!(ERRORS, "code" => "unsupported_media_type").increment(1);
            let body = request.into_body();
            return Box::pin(async move {
                drain(body).await;
                Ok(unsupported_media_type())
            });
        }
        let response = self.inner.call(request);
        Box::pin(async move {
            let mut response = response.await?;
            // A trailers-only response carries its status in the headers.
            remap(response.headers_mut());
            Ok(response.map(|inner| RemappedTrailers { inner }))
        })
    }
}

/// Whether a request's content type is gRPC's (`application/grpc`,
/// `application/grpc+proto`, …; the gRPC HTTP/2 protocol's test).
fn is_grpc(headers: &HeaderMap) -> bool {
    headers
        .get(header::CONTENT_TYPE)
        .and_then(|v| v.to_str().ok())
        .is_some_and(|v| {
            const GRPC: &str = "application/grpc";
            v.get(..GRPC.len())
                .is_some_and(|head| head.eq_ignore_ascii_case(GRPC))
                && matches!(v.as_bytes().get(GRPC.len()), None | Some(b'+' | b';'))
        })
}

/// Longest a refused request's body is read before the refusal is sent.
const DRAIN_LIMIT: std::time::Duration = std::time::Duration::from_millis(250);

/// Reads a refused request's body to its end (or for [`DRAIN_LIMIT`]), so the
/// refusal is not followed by a stream reset that some clients (curl 7.88)
/// report instead of the response.
async fn drain<B: http_body::Body>(body: B) {
    let mut body = std::pin::pin!(body);
    let read_all = async {
        while let Some(Ok(_)) = std::future::poll_fn(|cx| body.as_mut().poll_frame(cx)).await {}
    };
    let _ = tokio::time::timeout(DRAIN_LIMIT, read_all).await;
}

/// HTTP 415, the gRPC protocol's answer to a request that is not gRPC, so an
/// HTTP client does not read a gRPC error's 200 as success.
fn unsupported_media_type<B: Default>() -> Response<RemappedTrailers<B>> {
    let mut response = Response::new(RemappedTrailers {
        inner: B::default(),
    });
    *response.status_mut() = StatusCode::UNSUPPORTED_MEDIA_TYPE;
    response
        .headers_mut()
        .insert(header::ACCEPT, HeaderValue::from_static("application/grpc"));
    response
}

/// A response body whose trailers go through [`remap`].
pub struct RemappedTrailers<B> {
    inner: B,
}

impl<B> http_body::Body for RemappedTrailers<B>
where
    B: http_body::Body + Unpin,
{
    type Data = B::Data;
    type Error = B::Error;

    fn poll_frame(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
    ) -> Poll<Option<Result<Frame<Self::Data>, Self::Error>>> {
        match Pin::new(&mut self.get_mut().inner).poll_frame(cx) {
            Poll::Ready(Some(Ok(frame))) => Poll::Ready(Some(Ok(match frame.into_trailers() {
                Ok(mut trailers) => {
                    remap(&mut trailers);
                    Frame::trailers(trailers)
                }
                Err(frame) => frame,
            }))),
            other => other,
        }
    }

    fn is_end_stream(&self) -> bool {
        self.inner.is_end_stream()
    }

    fn size_hint(&self) -> http_body::SizeHint {
        self.inner.size_hint()
    }
}

/// Rewrites the status of a tonic protocol error in `headers` (or trailers).
fn remap(headers: &mut HeaderMap) {
    let Some(status) = tonic::Status::from_header_map(headers) else {
        return;
    };
    let message = status.message();
    let (code, message) = match status.code() {
        Code::Internal if message.starts_with(UNDECODABLE) => (
            Code::InvalidArgument,
            message.replacen(UNDECODABLE, "request: not a valid protobuf message", 1),
        ),
        Code::Internal if message.starts_with(BAD_COMPRESSED_FLAG) => (
            Code::InvalidArgument,
            "compressed_flag: the message's compressed flag is set but the request names no grpc-encoding; send it uncompressed (flag 0)".to_string(),
        ),
        Code::Internal if message.starts_with(INVALID_FLAG) => (
            Code::InvalidArgument,
            format!(
                "compressed_flag: {} (is this a gRPC message?)",
                message.trim_start_matches("protocol error: ")
            ),
        ),
        Code::OutOfRange if message.contains("decoded message length too large") => (
            Code::ResourceExhausted,
            format!("{message} (--max-body-bytes)"),
        ),
        _ => return,
    };
    let name = match code {
        Code::InvalidArgument => "invalid_argument",
        _ => "resource_exhausted",
    };
    metrics::counter!(ERRORS, "code" => name).increment(1);
    let _ = tonic::Status::new(code, message).add_header(headers);
}

const UNDECODABLE: &str = "failed to decode Protobuf message";
const BAD_COMPRESSED_FLAG: &str =
    "protocol error: received message with compressed-flag but no grpc-encoding";
const INVALID_FLAG: &str = "protocol error: received message with invalid compression flag";

#[cfg(test)]
mod tests {
    use super::*;

    fn headers(code: Code, message: &str) -> HeaderMap {
        let mut h = HeaderMap::new();
        tonic::Status::new(code, message)
            .add_header(&mut h)
            .unwrap();
        h
    }

    fn status(h: &HeaderMap) -> (Code, String) {
        let s = tonic::Status::from_header_map(h).unwrap();
        (s.code(), s.message().to_string())
    }

    #[test]
    fn undecodable_requests_become_invalid_argument_naming_the_field() {
        let mut h = headers(
            Code::Internal,
            "failed to decode Protobuf message: StepRequest.task: invalid string value: data is not UTF-8 encoded",
        );
        remap(&mut h);
        assert_eq!(
            status(&h),
            (
                Code::InvalidArgument,
                "request: not a valid protobuf message: StepRequest.task: invalid string value: data is not UTF-8 encoded".into()
            )
        );
    }

    #[test]
    fn oversize_messages_become_resource_exhausted_naming_the_flag() {
        let mut h = headers(
            Code::OutOfRange,
            "Error, decoded message length too large: found 9000000 bytes, the limit is: 8388608 bytes",
        );
        remap(&mut h);
        let (code, message) = status(&h);
        assert_eq!(code, Code::ResourceExhausted);
        assert!(message.ends_with("(--max-body-bytes)"), "{message}");
    }

    #[test]
    fn bad_compressed_flags_become_invalid_argument_naming_the_flag() {
        for message in [
            "protocol error: received message with compressed-flag but no grpc-encoding was specified",
            "protocol error: received message with invalid compression flag: 123 (valid flags are 0 and 1), while sending request",
        ] {
            let mut h = headers(Code::Internal, message);
            remap(&mut h);
            let (code, message) = status(&h);
            assert_eq!(code, Code::InvalidArgument);
            assert!(message.starts_with("compressed_flag: "), "{message}");
        }
    }

    #[test]
    fn only_grpc_content_types_are_grpc() {
        for (value, grpc) in [
            ("application/grpc", true),
            ("application/grpc+proto", true),
            ("Application/GRPC", true),
            ("application/json", false),
            ("application/grpc-web", false),
            ("application/grpcx", false),
        ] {
            let mut h = HeaderMap::new();
            h.insert(header::CONTENT_TYPE, HeaderValue::from_static(value));
            assert_eq!(is_grpc(&h), grpc, "{value}");
        }
        assert!(!is_grpc(&HeaderMap::new()));
    }

    #[test]
    fn the_services_own_errors_are_left_alone() {
        for (code, message) in [
            (Code::Internal, "internal error: model thread gone"),
            (Code::InvalidArgument, "task: must not be empty"),
            (Code::Ok, ""),
        ] {
            let mut h = headers(code, message);
            remap(&mut h);
            assert_eq!(status(&h), (code, message.to_string()));
        }
    }
}
