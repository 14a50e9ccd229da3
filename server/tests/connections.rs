//! Connection limits over real sockets on 127.0.0.1: the cap on open
//! connections, the watchdog on silent peers, slow headers, prefaces and
//! bodies, and HTTP/2 keep-alive keeping a quiet watch open.

use std::io::Cursor;
use std::net::SocketAddr;
use std::time::{Duration, Instant};

use rth_proto::v1 as pb;
use tokio::io::{AsyncReadExt, AsyncWriteExt};
use tokio::net::TcpStream;

mod common;
use common::{TestServer, HOME_STATE};

/// Writes `bytes` one at a time, `gap` apart, until the peer closes; then
/// keeps the writing side open (dropping it would send a FIN).
fn trickle(mut writer: tokio::net::tcp::OwnedWriteHalf, bytes: Vec<u8>, gap: Duration) {
    tokio::spawn(async move {
        for b in bytes {
            tokio::time::sleep(gap).await;
            if writer.write_all(&[b]).await.is_err() {
                return;
            }
        }
        tokio::time::sleep(Duration::from_secs(30)).await;
    });
}

async fn healthz_status(url: &str) -> (u16, String) {
    // A fresh client each time: a pooled connection would hold a slot.
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .build()
        .unwrap();
    match client.get(url).send().await {
        Ok(r) => (r.status().as_u16(), r.text().await.unwrap_or_default()),
        Err(e) => (0, e.to_string()),
    }
}

/// Polls `/healthz` until it answers `want` (the server admits and frees
/// connections on its own tasks); panics after 20 s.
async fn wait_for_healthz(url: &str, want: u16) -> String {
    let until = Instant::now() + Duration::from_secs(20);
    loop {
        let (status, body) = healthz_status(url).await;
        if status == want {
            return body;
        }
        assert!(
            Instant::now() < until,
            "/healthz kept answering {status}: {body}"
        );
        tokio::time::sleep(Duration::from_millis(50)).await;
    }
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn connections_beyond_the_cap_are_refused_with_the_reason_and_freed_slots_are_reused() {
    let t = TestServer::start(|cfg| cfg.max_connections = 2).await;
    let held_http = TcpStream::connect(t.server.http_addr).await.unwrap();
    let held_grpc = TcpStream::connect(t.server.grpc_addr).await.unwrap();
    let body = wait_for_healthz(&t.url("/healthz"), 503).await;
    assert!(body.contains("--max-connections"), "{body}");

    let err = common::plaintext_get_model(t.server.grpc_addr)
        .await
        .expect_err("a gRPC client over the cap is refused");
    // tonic: RESOURCE_EXHAUSTED with the GOAWAY's debug data as its source, or,
    // when it sees the close before it has read the GOAWAY, CANCELLED ("connection
    // closed", or "connection was not ready" when the close came before the
    // HTTP/2 handshake finished).
    assert!(
        err.contains("--max-connections")
            || err.contains("connection closed")
            || err.contains("connection was not ready"),
        "{err}"
    );

    drop((held_http, held_grpc));
    wait_for_healthz(&t.url("/healthz"), 200).await;
    let mut c = t.grpc().await;
    c.get_model(pb::GetModelRequest {}).await.unwrap();
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn silent_and_slow_connections_are_closed_by_their_deadlines() {
    let t = TestServer::start(|cfg| {
        cfg.idle_timeout_secs = 1;
        cfg.header_read_timeout_secs = 1;
        cfg.first_request_timeout_secs = 1;
    })
    .await;
    let addrs: [(SocketAddr, &[u8]); 3] = [
        // Says nothing at all.
        (t.server.http_addr, b""),
        // Slowloris: a header line every 200 ms, never the blank line.
        (
            t.server.http_addr,
            b"GET /healthz HTTP/1.1\r\nhost: x\r\nx-a: 1\r\nx-b: 2\r\nx-c: 3\r\nx-d: 4\r\nx-e: 5\r\nx-f: 6\r\n",
        ),
        // The HTTP/2 preface, a byte every 200 ms.
        (t.server.grpc_addr, b"PRI * HTTP/2.0\r\n\r\nSM\r\n\r\n"),
    ];
    for (addr, trickled) in addrs {
        let started = Instant::now();
        let (mut read, write) = TcpStream::connect(addr).await.unwrap().into_split();
        trickle(write, trickled.to_vec(), Duration::from_millis(200));
        let mut buf = [0u8; 4096];
        let closed = tokio::time::timeout(Duration::from_secs(20), async {
            while !matches!(read.read(&mut buf).await, Ok(0) | Err(_)) {}
        })
        .await;
        assert!(
            closed.is_ok(),
            "{addr} with {:?} trickled was still open after 20 s",
            String::from_utf8_lossy(trickled)
        );
        assert!(
            started.elapsed() >= Duration::from_millis(900),
            "{addr} closed after {:?}",
            started.elapsed()
        );
    }
    // The server goes on.
    wait_for_healthz(&t.url("/healthz"), 200).await;
    t.server.shutdown().await;
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn a_body_that_stalls_gets_408_naming_the_flag() {
    let t = TestServer::start(|cfg| cfg.body_read_timeout_secs = 1).await;
    let mut stream = TcpStream::connect(t.server.http_addr).await.unwrap();
    stream
        .write_all(
            b"POST /v1/label HTTP/1.1\r\nhost: x\r\ncontent-type: application/json\r\ncontent-length: 100\r\n\r\n{\"task\"",
        )
        .await
        .unwrap();
    let started = Instant::now();
    let mut response = Vec::new();
    let mut buf = [0u8; 4096];
    let head_and_body = tokio::time::timeout(Duration::from_secs(20), async {
        loop {
            let n = stream.read(&mut buf).await.unwrap_or(0);
            response.extend_from_slice(&buf[..n]);
            if n == 0 || String::from_utf8_lossy(&response).contains("--body-read-timeout-secs") {
                break;
            }
        }
    })
    .await;
    let text = String::from_utf8_lossy(&response).to_string();
    assert!(head_and_body.is_ok(), "no answer in 20 s: {text}");
    assert!(text.starts_with("HTTP/1.1 408"), "{text}");
    assert!(text.contains("request_timeout"), "{text}");
    assert!(started.elapsed() >= Duration::from_millis(900));
    t.server.shutdown().await;
}

fn png(shade: u8) -> Vec<u8> {
    let img = image::RgbImage::from_fn(32, 32, |x, y| image::Rgb([x as u8, y as u8, shade]));
    let mut out = Cursor::new(Vec::new());
    img.write_to(&mut out, image::ImageFormat::Png).unwrap();
    out.into_inner()
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn keepalive_pings_hold_a_quiet_watch_open_past_the_idle_timeout() {
    let t = TestServer::start(|cfg| {
        cfg.idle_timeout_secs = 2;
        cfg.http2_keepalive_secs = 1;
    })
    .await;
    let mut c = t.grpc().await;
    let step = pb::StepRequest {
        session_id: "quiet".into(),
        episode_id: "ep-1".into(),
        task: "pick the red cube".into(),
        frame: Some(pb::Frame {
            image: Some(pb::frame::Image::Encoded(png(3))),
        }),
        mode: pb::QueryingMode::Flat as i32,
        state: HOME_STATE.to_vec(),
        ..Default::default()
    };
    c.step(step.clone()).await.unwrap();
    let mut watch = c
        .watch_session(pb::WatchSessionRequest {
            session_id: "quiet".into(),
        })
        .await
        .unwrap()
        .into_inner();
    let snapshot = watch.message().await.unwrap().unwrap();
    assert!(snapshot.snapshot);
    // Twice the idle timeout with no request on the connection.
    tokio::time::sleep(Duration::from_secs(4)).await;
    let mut other = t.grpc().await;
    other.step(step).await.unwrap();
    let event = tokio::time::timeout(Duration::from_secs(20), watch.message())
        .await
        .expect("the watch delivers the next step")
        .expect("the watch's connection is still open")
        .expect("the watch did not end");
    assert!(!event.snapshot);
    t.server.shutdown().await;
}
