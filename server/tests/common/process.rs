//! The `rth-server` binary as a child process on 127.0.0.1, for the tests and
//! benches that must kill it, signal it or limit its file descriptors.
#![allow(dead_code)] // each user takes the part it needs

use std::net::{SocketAddr, TcpListener};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// Two free loopback ports (bound, then released for the server to take).
fn free_addrs() -> (SocketAddr, SocketAddr) {
    let a = TcpListener::bind("127.0.0.1:0").unwrap();
    let b = TcpListener::bind("127.0.0.1:0").unwrap();
    (a.local_addr().unwrap(), b.local_addr().unwrap())
}

pub struct ServerProcess {
    pub child: Child,
    pub grpc: SocketAddr,
    pub http: SocketAddr,
    pub corrections: PathBuf,
    /// Holds the recording when the server made its own directory.
    _dir: Option<tempfile::TempDir>,
}

impl ServerProcess {
    /// Starts the binary under `ulimit -n <nofile>`, recording into a new
    /// directory, and waits for `/readyz`.
    pub async fn start(nofile: u32, extra: &[&str]) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let mut server = Self::start_recording_to(
            &dir.path().join("corrections.rthc"),
            nofile,
            extra,
            Duration::from_secs(90),
        )
        .await
        .expect("the server became ready");
        server._dir = Some(dir);
        server
    }

    /// Starts the binary recording to `corrections` (which may already
    /// hold records) and waits up to `ready_within` for `/readyz`; `None`
    /// if it exited or was not ready by then.
    pub async fn start_recording_to(
        corrections: &Path,
        nofile: u32,
        extra: &[&str],
        ready_within: Duration,
    ) -> Option<Self> {
        let (grpc, http) = free_addrs();
        let child = Command::new("sh")
            .arg("-c")
            .arg(format!("ulimit -n {nofile} && exec \"$0\" \"$@\""))
            .arg(env!("CARGO_BIN_EXE_rth-server"))
            .args(["--grpc-addr", &grpc.to_string()])
            .args(["--http-addr", &http.to_string()])
            .arg("--corrections")
            .arg(corrections)
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::null())
            .spawn()
            .unwrap();
        let mut server = Self {
            child,
            grpc,
            http,
            corrections: corrections.to_path_buf(),
            _dir: None,
        };
        let until = Instant::now() + ready_within;
        while get(&server.url("/readyz")).await != Some(200) {
            if Instant::now() >= until || server.child.try_wait().unwrap().is_some() {
                return None;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        Some(server)
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.http, path)
    }

    /// SIGKILL: no shutdown path runs.
    pub fn kill_9(&mut self) {
        self.child.kill().unwrap();
        self.child.wait().unwrap();
    }

    /// CPU seconds (user + system) the process has used.
    pub fn cpu_seconds(&self) -> f64 {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.child.id())).unwrap();
        // Fields after the parenthesized command name; utime and stime are the 14th and 15th.
        let fields: Vec<&str> = stat
            .rsplit_once(')')
            .unwrap()
            .1
            .split_whitespace()
            .collect();
        let ticks: f64 = fields[11].parse::<f64>().unwrap() + fields[12].parse::<f64>().unwrap();
        let hz = Command::new("getconf").arg("CLK_TCK").output().unwrap();
        ticks
            / String::from_utf8_lossy(&hz.stdout)
                .trim()
                .parse::<f64>()
                .unwrap()
    }
}

impl Drop for ServerProcess {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The status of a GET, or `None` if it got no answer within 5 s.
pub async fn get(url: &str) -> Option<u16> {
    let client = reqwest::Client::builder()
        .pool_max_idle_per_host(0)
        .timeout(Duration::from_secs(5))
        .build()
        .unwrap();
    client
        .get(url)
        .send()
        .await
        .ok()
        .map(|r| r.status().as_u16())
}
