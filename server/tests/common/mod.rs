//! The real server on 127.0.0.1 with ephemeral ports, for integration tests.

use std::time::Duration;

use rth_proto::v1::policy_client::PolicyClient;
use rth_server::config::ServerConfig;
use rth_server::RunningServer;
use tonic::transport::Channel;

/// The simulator's home pose as robot state (hand_x, hand_y, hand_z, hand_yaw, gripper),
/// which the embedded checkpoint reads beside each frame.
#[allow(dead_code)]
pub const HOME_STATE: [f32; 5] = [0.0, 0.0, 0.25, 0.0, -1.0];

pub struct TestServer {
    pub server: RunningServer,
    /// Holds the corrections file; removed when the server is dropped.
    #[allow(dead_code)]
    pub dir: tempfile::TempDir,
}

impl TestServer {
    pub async fn start(configure: impl FnOnce(&mut ServerConfig)) -> Self {
        let dir = tempfile::tempdir().unwrap();
        let mut cfg = ServerConfig::for_tests(dir.path().join("corrections.rthc"));
        cfg.max_wait_ms = 5;
        configure(&mut cfg);
        let server = rth_server::start(cfg).await.unwrap();
        server.wait_ready(Duration::from_secs(60)).await.unwrap();
        Self { server, dir }
    }

    #[allow(dead_code)]
    pub async fn grpc(&self) -> PolicyClient<Channel> {
        PolicyClient::connect(format!("http://{}", self.server.grpc_addr))
            .await
            .unwrap()
    }

    pub fn url(&self, path: &str) -> String {
        format!("http://{}{}", self.server.http_addr, path)
    }

    /// The JSON body of `GET path` over HTTP.
    #[allow(dead_code)]
    pub async fn get_json(&self, path: &str) -> serde_json::Value {
        reqwest::get(self.url(path))
            .await
            .unwrap()
            .json()
            .await
            .unwrap()
    }
}

/// GetModel from a fresh plaintext gRPC client of `addr`, with either
/// failure (connecting or the call) as text.
#[allow(dead_code)]
pub async fn plaintext_get_model(addr: std::net::SocketAddr) -> Result<(), String> {
    let mut c = PolicyClient::connect(format!("http://{addr}"))
        .await
        .map_err(|e| e.to_string())?;
    c.get_model(rth_proto::v1::GetModelRequest {})
        .await
        .map(|_| ())
        .map_err(|s| s.to_string())
}
