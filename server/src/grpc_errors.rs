//! Rewrites the statuses tonic gives malformed requests before the service
//! sees them, so clients get the code their mistake deserves, and counts
//! them in `rth_errors_total` with the service's own errors:
//!
//! - a request that does not decode (garbage or truncated protobuf, a
//!   non-UTF-8 string, a wrong wire type) comes from tonic as `INTERNAL`;
//!   it becomes `INVALID_ARGUMENT` with prost's message, which names the field;
//! - a message over `--max-body-bytes` comes as `OUT_OF_RANGE`; it becomes
//!   `RESOURCE_EXHAUSTED` (what the gRPC spec asks of servers) naming the flag.
//!
//! Left as tonic answers them: a compressed-flag without `grpc-encoding`
//! (`INTERNAL`, as the gRPC compression spec requires) and an unknown
//! method (`UNIMPLEMENTED`).

use std::pin::Pin;
use std::task::{Context, Poll};

use axum::http::{HeaderMap, Request, Response};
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
{
    type Response = Response<RemappedTrailers<ResBody>>;
    type Error = S::Error;
    type Future =
        Pin<Box<dyn std::future::Future<Output = Result<Self::Response, Self::Error>> + Send>>;

    fn poll_ready(&mut self, cx: &mut Context<'_>) -> Poll<Result<(), Self::Error>> {
        self.inner.poll_ready(cx)
    }

    fn call(&mut self, request: Request<ReqBody>) -> Self::Future {
        let response = self.inner.call(request);
        Box::pin(async move {
            let mut response = response.await?;
            // A trailers-only response carries its status in the headers.
            remap(response.headers_mut());
            Ok(response.map(|inner| RemappedTrailers { inner }))
        })
    }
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
