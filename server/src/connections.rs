//! Accepting TCP connections on every listener: a cap on open connections
//! (the ones over it are refused with a message in the listener's protocol),
//! backoff when `accept` fails (out of file descriptors, say), and a watchdog
//! that closes connections whose peer goes silent or never sends a request.

use std::future::Future;
use std::io;
use std::net::SocketAddr;
use std::pin::Pin;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::Arc;
use std::task::{Context, Poll};
use std::time::Duration;

use tokio::io::{AsyncRead, AsyncReadExt, AsyncWrite, AsyncWriteExt, ReadBuf};
use tokio::net::{TcpListener, TcpStream};
use tokio::sync::{OwnedSemaphorePermit, Semaphore};
use tokio::time::{Instant, Sleep};

use crate::metrics::{ACCEPT_ERRORS, CONNECTIONS_CLOSED, CONNECTIONS_REFUSED, OPEN_CONNECTIONS};

/// How long connections may live without doing anything useful.
#[derive(Debug, Clone, Copy)]
pub struct ConnectionLimits {
    /// Open connections over all listeners together.
    pub max_connections: usize,
    /// A connection that neither sends nor receives a byte for this long is closed.
    pub idle_timeout: Duration,
    /// A connection that has not sent a whole request this long after
    /// connecting is closed (slow handshakes, trickled prefaces).
    pub first_request_timeout: Duration,
}

/// The open-connection budget that all listeners draw from.
#[derive(Clone)]
pub struct Gate {
    slots: Arc<Semaphore>,
    limits: ConnectionLimits,
}

impl Gate {
    pub fn new(limits: ConnectionLimits) -> Self {
        Self {
            slots: Arc::new(Semaphore::new(limits.max_connections)),
            limits,
        }
    }
}

/// What a listener speaks, which decides how a refusal is worded.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Protocol {
    /// HTTP/1.1 or h2c: refused with a `503` response.
    Http,
    /// gRPC over h2c with prior knowledge: refused with an HTTP/2 `GOAWAY`
    /// (`ENHANCE_YOUR_CALM`) whose debug data says why.
    Grpc,
}

/// Accept errors back off from this to [`MAX_BACKOFF`], doubling.
const MIN_BACKOFF: Duration = Duration::from_millis(5);
const MAX_BACKOFF: Duration = Duration::from_secs(1);

/// One listener's accept loop.
pub struct Acceptor {
    listener: TcpListener,
    gate: Gate,
    protocol: Protocol,
    name: &'static str,
    backoff: Duration,
}

impl Acceptor {
    pub fn new(listener: TcpListener, gate: Gate, protocol: Protocol, name: &'static str) -> Self {
        metrics::gauge!(OPEN_CONNECTIONS, "listener" => name).set(0.0);
        Self {
            listener,
            gate,
            protocol,
            name,
            backoff: MIN_BACKOFF,
        }
    }

    /// The next admitted connection. Connections over the cap are refused
    /// here (on their own task) and never returned; errors that leave the
    /// listener unable to accept make it wait before it tries again.
    pub async fn accept(&mut self) -> (Connection, SocketAddr) {
        loop {
            match self.listener.accept().await {
                Ok((tcp, addr)) => {
                    self.backoff = MIN_BACKOFF;
                    let _ = tcp.set_nodelay(true);
                    match self.gate.slots.clone().try_acquire_owned() {
                        Ok(permit) => return (self.admit(tcp, permit), addr),
                        Err(_) => {
                            metrics::counter!(CONNECTIONS_REFUSED, "listener" => self.name)
                                .increment(1);
                            let message = format!(
                                "too many connections: the server holds its limit of {} (--max-connections); retry later",
                                self.gate.limits.max_connections
                            );
                            tokio::spawn(refuse(tcp, self.protocol, Refusal::Overloaded, message));
                        }
                    }
                }
                // The peer gave up before we accepted; nothing is wrong here.
                Err(e) if is_peer_error(&e) => continue,
                Err(e) => {
                    metrics::counter!(ACCEPT_ERRORS, "listener" => self.name).increment(1);
                    if self.backoff == MIN_BACKOFF || self.backoff == MAX_BACKOFF {
                        tracing::warn!(
                            listener = self.name,
                            "accept failed: {e}; retrying in {:?}",
                            self.backoff
                        );
                    }
                    tokio::time::sleep(self.backoff).await;
                    self.backoff = (self.backoff * 2).min(MAX_BACKOFF);
                }
            }
        }
    }

    fn admit(&self, tcp: TcpStream, permit: OwnedSemaphorePermit) -> Connection {
        metrics::gauge!(OPEN_CONNECTIONS, "listener" => self.name).increment(1.0);
        let limits = self.gate.limits;
        let now = Instant::now();
        Connection {
            tcp,
            watchdog: Watchdog {
                idle_timeout: limits.idle_timeout,
                last_activity: now,
                first_request_by: Some(now + limits.first_request_timeout),
                first_request: FirstRequest::default(),
                timer: Box::pin(tokio::time::sleep_until(now + limits.idle_timeout)),
            },
            _slot: Slot {
                _permit: permit,
                listener: self.name,
            },
        }
    }
}

fn is_peer_error(e: &io::Error) -> bool {
    matches!(
        e.kind(),
        io::ErrorKind::ConnectionRefused
            | io::ErrorKind::ConnectionAborted
            | io::ErrorKind::ConnectionReset
    )
}

/// Why a connection is turned away, which decides the status it gets.
#[derive(Debug, Clone, Copy)]
enum Refusal {
    /// Over the connection cap: HTTP 503 with a retry hint, or GOAWAY
    /// `ENHANCE_YOUR_CALM`.
    Overloaded,
    /// Plaintext to a TLS listener: HTTP 400, or GOAWAY `PROTOCOL_ERROR`.
    PlaintextToTls,
}

/// Tells the peer why, then closes. Reads what the peer sent until it
/// closes too (at most a second), so the kernel does not answer its unread
/// bytes with a reset that would swallow the message.
async fn refuse(mut tcp: TcpStream, protocol: Protocol, why: Refusal, message: String) {
    let bytes = match protocol {
        Protocol::Http => http_refusal(why, &message),
        Protocol::Grpc => grpc_refusal(why, &message),
    };
    let _ = tokio::time::timeout(Duration::from_secs(1), async {
        tcp.write_all(&bytes).await?;
        tcp.shutdown().await?;
        let mut sink = [0u8; 4096];
        while tcp.read(&mut sink).await? > 0 {}
        io::Result::Ok(())
    })
    .await;
}

fn http_refusal(why: Refusal, message: &str) -> Vec<u8> {
    let status = match why {
        Refusal::Overloaded => "503 Service Unavailable\r\nretry-after: 1",
        Refusal::PlaintextToTls => "400 Bad Request",
    };
    format!(
        "HTTP/1.1 {status}\r\ncontent-type: text/plain\r\nconnection: close\r\ncontent-length: {}\r\n\r\n{message}\n",
        message.len() + 1
    )
    .into_bytes()
}

/// An empty SETTINGS frame (the server's connection preface), then GOAWAY
/// with last stream 0, an error code for `why` and `message` as debug data.
fn grpc_refusal(why: Refusal, message: &str) -> Vec<u8> {
    const SETTINGS: u8 = 0x4;
    const GOAWAY: u8 = 0x7;
    let code: u32 = match why {
        Refusal::Overloaded => 0xb,     // ENHANCE_YOUR_CALM
        Refusal::PlaintextToTls => 0x1, // PROTOCOL_ERROR
    };
    let frame = |kind: u8, payload: &[u8]| {
        let len = payload.len() as u32;
        let mut f = len.to_be_bytes()[1..].to_vec();
        f.extend([kind, 0, 0, 0, 0, 0]);
        f.extend_from_slice(payload);
        f
    };
    let mut goaway = 0u32.to_be_bytes().to_vec();
    goaway.extend(code.to_be_bytes());
    goaway.extend_from_slice(message.as_bytes());
    let mut bytes = frame(SETTINGS, &[]);
    bytes.extend(frame(GOAWAY, &goaway));
    bytes
}

/// Marks that a connection has delivered a whole request; the protocol layer
/// (hyper or tonic) calls [`FirstRequest::seen`] when one arrives.
#[derive(Clone, Default, Debug)]
pub struct FirstRequest(Arc<AtomicBool>);

impl FirstRequest {
    pub fn seen(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    fn was_seen(&self) -> bool {
        self.0.load(Ordering::Relaxed)
    }
}

/// Holds a connection's place under the cap until it closes.
struct Slot {
    _permit: OwnedSemaphorePermit,
    listener: &'static str,
}

impl Drop for Slot {
    fn drop(&mut self) {
        metrics::gauge!(OPEN_CONNECTIONS, "listener" => self.listener).decrement(1.0);
    }
}

/// Fails a pending read once the peer has been silent for the idle timeout,
/// or has not sent a request by its first-request deadline.
struct Watchdog {
    idle_timeout: Duration,
    last_activity: Instant,
    first_request_by: Option<Instant>,
    first_request: FirstRequest,
    timer: Pin<Box<Sleep>>,
}

impl Watchdog {
    fn touch(&mut self) {
        self.last_activity = Instant::now();
    }

    fn touch_if_written(&mut self, written: Poll<io::Result<usize>>) -> Poll<io::Result<usize>> {
        if let Poll::Ready(Ok(n)) = written {
            if n > 0 {
                self.touch();
            }
        }
        written
    }

    fn deadline(&mut self) -> (Instant, &'static str) {
        let idle = (self.last_activity + self.idle_timeout, "idle");
        match self.first_request_by {
            Some(by) if !self.first_request.was_seen() && by < idle.0 => (by, "no_request"),
            Some(_) if self.first_request.was_seen() => {
                self.first_request_by = None;
                idle
            }
            _ => idle,
        }
    }

    fn poll_expired(&mut self, cx: &mut Context<'_>) -> Poll<io::Error> {
        loop {
            let (deadline, reason) = self.deadline();
            if deadline <= Instant::now() {
                metrics::counter!(CONNECTIONS_CLOSED, "reason" => reason).increment(1);
                let message = match reason {
                    "idle" => "connection idle past --idle-timeout-secs",
                    _ => "no request within --first-request-timeout-secs of connecting",
                };
                return Poll::Ready(io::Error::new(io::ErrorKind::TimedOut, message));
            }
            if self.timer.deadline() != deadline {
                self.timer.as_mut().reset(deadline);
            }
            if self.timer.as_mut().poll(cx).is_pending() {
                return Poll::Pending;
            }
        }
    }
}

/// An admitted TCP connection: reads fail once its [`Watchdog`] expires.
pub struct Connection {
    tcp: TcpStream,
    watchdog: Watchdog,
    _slot: Slot,
}

impl Connection {
    pub fn first_request(&self) -> FirstRequest {
        self.watchdog.first_request.clone()
    }

    pub fn peer_addr(&self) -> io::Result<SocketAddr> {
        self.tcp.peer_addr()
    }

    pub fn local_addr(&self) -> io::Result<SocketAddr> {
        self.tcp.local_addr()
    }

    /// The first byte the peer sends, without consuming it; the watchdog's
    /// first-request deadline bounds the wait.
    pub async fn first_byte(&self) -> io::Result<u8> {
        let by = self
            .watchdog
            .first_request_by
            .unwrap_or(self.watchdog.last_activity + self.watchdog.idle_timeout);
        let mut byte = [0u8; 1];
        match tokio::time::timeout_at(by, self.tcp.peek(&mut byte)).await {
            Ok(Ok(0)) => Err(io::ErrorKind::UnexpectedEof.into()),
            Ok(Ok(_)) => Ok(byte[0]),
            Ok(Err(e)) => Err(e),
            Err(_) => {
                metrics::counter!(CONNECTIONS_CLOSED, "reason" => "no_request").increment(1);
                Err(io::Error::new(
                    io::ErrorKind::TimedOut,
                    "no request within --first-request-timeout-secs of connecting",
                ))
            }
        }
    }

    /// Tells a peer that spoke plaintext to a TLS listener to use TLS, and closes.
    pub async fn refuse_plaintext(self, protocol: Protocol, message: String) {
        refuse(self.tcp, protocol, Refusal::PlaintextToTls, message).await;
    }

    pub fn connect_info(&self) -> GrpcConnectInfo {
        GrpcConnectInfo {
            remote_addr: self.peer_addr().ok(),
            first_request: self.first_request(),
        }
    }
}

impl AsyncRead for Connection {
    fn poll_read(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &mut ReadBuf<'_>,
    ) -> Poll<io::Result<()>> {
        let this = self.get_mut();
        let before = buf.filled().len();
        match Pin::new(&mut this.tcp).poll_read(cx, buf) {
            Poll::Ready(result) => {
                if buf.filled().len() > before {
                    this.watchdog.touch();
                }
                Poll::Ready(result)
            }
            Poll::Pending => this.watchdog.poll_expired(cx).map(Err),
        }
    }
}

impl AsyncWrite for Connection {
    fn poll_write(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        buf: &[u8],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let written = Pin::new(&mut this.tcp).poll_write(cx, buf);
        this.watchdog.touch_if_written(written)
    }

    fn poll_write_vectored(
        self: Pin<&mut Self>,
        cx: &mut Context<'_>,
        bufs: &[io::IoSlice<'_>],
    ) -> Poll<io::Result<usize>> {
        let this = self.get_mut();
        let written = Pin::new(&mut this.tcp).poll_write_vectored(cx, bufs);
        this.watchdog.touch_if_written(written)
    }

    fn is_write_vectored(&self) -> bool {
        self.tcp.is_write_vectored()
    }

    fn poll_flush(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_flush(cx)
    }

    fn poll_shutdown(self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<io::Result<()>> {
        Pin::new(&mut self.get_mut().tcp).poll_shutdown(cx)
    }
}

/// What tonic keeps of a gRPC connection: the peer's address (for
/// `Request::remote_addr`-style logging) and its first-request mark.
#[derive(Clone, Debug)]
pub struct GrpcConnectInfo {
    pub remote_addr: Option<SocketAddr>,
    pub first_request: FirstRequest,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn grpc_refusal_is_a_settings_then_goaway_frame() {
        let bytes = grpc_refusal(Refusal::Overloaded, "full");
        assert_eq!(&bytes[..9], &[0, 0, 0, 4, 0, 0, 0, 0, 0]);
        let goaway = &bytes[9..];
        assert_eq!(&goaway[..3], &[0, 0, 12], "length: 8 + 4 bytes of message");
        assert_eq!(goaway[3], 7);
        assert_eq!(&goaway[9..13], &[0, 0, 0, 0], "last stream id");
        assert_eq!(&goaway[13..17], &[0, 0, 0, 0xb], "ENHANCE_YOUR_CALM");
        assert_eq!(&goaway[17..], b"full");
    }

    #[test]
    fn http_refusal_has_a_matching_content_length() {
        let text = String::from_utf8(http_refusal(Refusal::Overloaded, "busy")).unwrap();
        let (head, body) = text.split_once("\r\n\r\n").unwrap();
        assert!(head.starts_with("HTTP/1.1 503 "));
        assert!(head.contains(&format!("content-length: {}", body.len())));
    }

    fn limits(max: usize, idle_ms: u64, first_ms: u64) -> ConnectionLimits {
        ConnectionLimits {
            max_connections: max,
            idle_timeout: Duration::from_millis(idle_ms),
            first_request_timeout: Duration::from_millis(first_ms),
        }
    }

    async fn acceptor(limits: ConnectionLimits) -> (Acceptor, SocketAddr) {
        let listener = TcpListener::bind("127.0.0.1:0").await.unwrap();
        let addr = listener.local_addr().unwrap();
        (
            Acceptor::new(listener, Gate::new(limits), Protocol::Http, "test"),
            addr,
        )
    }

    #[tokio::test]
    async fn a_silent_peer_is_cut_off_at_the_idle_timeout() {
        let (mut acceptor, addr) = acceptor(limits(4, 200, 60_000)).await;
        let _client = TcpStream::connect(addr).await.unwrap();
        let (mut conn, _) = acceptor.accept().await;
        conn.first_request().seen();
        let started = Instant::now();
        let err = conn.read(&mut [0u8; 8]).await.unwrap_err();
        assert_eq!(err.kind(), io::ErrorKind::TimedOut);
        assert!(err.to_string().contains("--idle-timeout-secs"), "{err}");
        assert!(started.elapsed() >= Duration::from_millis(200));
    }

    #[tokio::test]
    async fn a_peer_that_trickles_bytes_but_sends_no_request_is_cut_off() {
        let (mut acceptor, addr) = acceptor(limits(4, 5_000, 500)).await;
        let mut client = TcpStream::connect(addr).await.unwrap();
        let (mut conn, _) = acceptor.accept().await;
        let reader = tokio::spawn(async move {
            let mut buf = [0u8; 8];
            loop {
                if let Err(e) = conn.read(&mut buf).await {
                    return e;
                }
            }
        });
        for _ in 0..100 {
            tokio::time::sleep(Duration::from_millis(50)).await;
            if client.write_all(b"P").await.is_err() {
                break;
            }
        }
        let err = reader.await.unwrap();
        assert!(
            err.to_string().contains("--first-request-timeout-secs"),
            "{err}"
        );
    }

    #[tokio::test]
    async fn connections_over_the_cap_are_refused_and_a_freed_slot_is_reused() {
        let (mut acceptor, addr) = acceptor(limits(1, 60_000, 60_000)).await;
        let _first = TcpStream::connect(addr).await.unwrap();
        let (held, _) = acceptor.accept().await;
        let refused = tokio::spawn(async move {
            let mut second = TcpStream::connect(addr).await.unwrap();
            let mut reply = String::new();
            second.read_to_string(&mut reply).await.unwrap();
            reply
        });
        let third = tokio::spawn(async move {
            // Accepting again refuses the second connection, then admits the
            // third once the held one is gone.
            let (conn, _) = acceptor.accept().await;
            drop(conn);
        });
        let reply = refused.await.unwrap();
        assert!(reply.starts_with("HTTP/1.1 503"), "{reply}");
        assert!(reply.contains("--max-connections"), "{reply}");
        drop(held);
        let _client = TcpStream::connect(addr).await.unwrap();
        tokio::time::timeout(Duration::from_secs(10), third)
            .await
            .expect("a freed slot admits the next connection")
            .unwrap();
    }
}
