//! Serves an axum router over HTTP/1.1 and h2c on the connections an
//! [`Acceptor`] admits, with hyper's header-read timeout and HTTP/2
//! keep-alive pings and stream limit; on stop, connections finish what they
//! are doing and close.

use std::time::Duration;

use hyper::body::Incoming;
use hyper_util::rt::{TokioExecutor, TokioIo, TokioTimer};
use hyper_util::server::conn::auto;
use tokio::sync::watch;
use tower::ServiceExt;

use crate::connections::{Acceptor, Protocol};
use crate::tls::{self, Tls};

/// Protocol-level limits shared by the HTTP and gRPC listeners.
#[derive(Debug, Clone, Copy)]
pub struct ProtocolLimits {
    /// HTTP/1.1: a request's headers must arrive within this, also while a
    /// kept-alive connection waits for its next request.
    pub header_read_timeout: Duration,
    /// HTTP/2: ping the peer after this long without frames...
    pub keepalive_interval: Duration,
    /// ...and close the connection when the ping goes unanswered this long.
    pub keepalive_timeout: Duration,
    /// HTTP/2: streams (requests) one connection may have open at once.
    pub max_concurrent_streams: u32,
}

/// Waits for the server's stop signal.
pub async fn stopped(mut stop: watch::Receiver<bool>) {
    let _ = stop.wait_for(|s| *s).await;
}

/// Serves `router` on `acceptor` until `stop`, then waits for open
/// connections to finish.
pub fn serve(
    mut acceptor: Acceptor,
    router: axum::Router,
    limits: ProtocolLimits,
    tls: Option<Tls>,
    stop: watch::Receiver<bool>,
) -> tokio::task::JoinHandle<()> {
    tokio::spawn(async move {
        let mut builder = auto::Builder::new(TokioExecutor::new());
        builder
            .http1()
            .timer(TokioTimer::new())
            .header_read_timeout(limits.header_read_timeout);
        builder
            .http2()
            .timer(TokioTimer::new())
            // Websockets over HTTP/2 (RFC 8441).
            .enable_connect_protocol()
            .max_concurrent_streams(limits.max_concurrent_streams)
            .keep_alive_interval(limits.keepalive_interval)
            .keep_alive_timeout(limits.keepalive_timeout);
        // Every connection task holds a receiver; `closed()` resolves when all are gone.
        let (open_tx, _) = watch::channel(());
        loop {
            let (connection, _) = tokio::select! {
                admitted = acceptor.accept() => admitted,
                _ = stopped(stop.clone()) => break,
            };
            let first_request = connection.first_request();
            let router = router.clone();
            let service = hyper::service::service_fn(move |request: hyper::Request<Incoming>| {
                first_request.seen();
                router.clone().oneshot(request)
            });
            let builder = builder.clone();
            let stop = stop.clone();
            let open = open_tx.subscribe();
            let tls = tls.clone();
            tokio::spawn(async move {
                let connection =
                    match tls::establish(connection, tls.as_ref(), Protocol::Http).await {
                        Ok(connection) => connection,
                        Err(e) => {
                            tracing::debug!("HTTP connection not established: {e}");
                            return;
                        }
                    };
                let served =
                    builder.serve_connection_with_upgrades(TokioIo::new(connection), service);
                tokio::pin!(served);
                tokio::select! {
                    result = served.as_mut() => {
                        if let Err(e) = result {
                            tracing::debug!("HTTP connection ended: {e}");
                        }
                    }
                    _ = stopped(stop) => {
                        served.as_mut().graceful_shutdown();
                        let _ = served.await;
                    }
                }
                drop(open);
            });
        }
        drop(acceptor);
        open_tx.closed().await;
    })
}
