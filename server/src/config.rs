//! Server configuration: command-line flags, each with an environment-variable fallback.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::Parser;

#[derive(Debug, Clone, Parser)]
#[command(name = "rth-server", about = "Serve an RT-H policy over gRPC and HTTP")]
pub struct ServerConfig {
    /// gRPC listen address.
    #[arg(long, env = "RTH_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,
    /// HTTP (JSON, metrics, health) listen address.
    #[arg(long, env = "RTH_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,
    /// Checkpoint directory; the embedded trained `rth-tabletop` when unset.
    #[arg(long, env = "RTH_CHECKPOINT")]
    pub checkpoint: Option<PathBuf>,
    /// Model threads (RAYON_NUM_THREADS is set to this).
    #[arg(long, env = "RTH_MODEL_THREADS", default_value_t = 1)]
    pub threads: usize,
    /// Most live queries decoded together.
    #[arg(long, env = "RTH_MAX_BATCH", default_value_t = 64)]
    pub max_batch: usize,
    /// How long an idle model waits for a batch to form, in milliseconds.
    #[arg(long, env = "RTH_MAX_WAIT_MS", default_value_t = 2)]
    pub max_wait_ms: u64,
    /// Frame jobs that may wait for the model; beyond this requests get
    /// RESOURCE_EXHAUSTED / 429.
    #[arg(long, env = "RTH_QUEUE_CAPACITY", default_value_t = 256)]
    pub queue_capacity: usize,
    /// Deadline of a request that sets none, in milliseconds.
    #[arg(long, env = "RTH_DEFAULT_DEADLINE_MS", default_value_t = 2000)]
    pub default_deadline_ms: u64,
    /// Sessions idle longer than this are dropped, in seconds.
    #[arg(long, env = "RTH_SESSION_IDLE_SECS", default_value_t = 600)]
    pub session_idle_secs: u64,
    /// Where corrected steps are recorded; a relative path is taken from the
    /// directory the server starts in (the log names the absolute path).
    #[arg(long, env = "RTH_CORRECTIONS", default_value = "corrections.rthc")]
    pub corrections: PathBuf,
    /// Accept corrections that the motion grammar cannot parse (free text).
    #[arg(long, env = "RTH_ALLOW_FREE_TEXT_CORRECTIONS", default_value_t = false)]
    pub allow_free_text_corrections: bool,
    /// Largest HTTP request body, in bytes.
    #[arg(long, env = "RTH_MAX_BODY_BYTES", default_value_t = 8 << 20)]
    pub max_body_bytes: usize,
    /// File with one accepted bearer token per line; enables auth.
    #[arg(long, env = "RTH_AUTH_TOKENS_FILE")]
    pub auth_tokens_file: Option<PathBuf>,
    /// Comma-separated accepted bearer tokens; enables auth.
    #[arg(long, env = "RTH_AUTH_TOKENS", hide_env_values = true)]
    pub auth_tokens: Option<String>,
}

impl ServerConfig {
    pub fn default_deadline(&self) -> Duration {
        Duration::from_millis(self.default_deadline_ms)
    }

    /// The accepted bearer tokens; empty means auth is off.
    pub fn tokens(&self) -> anyhow::Result<Vec<String>> {
        let mut tokens: Vec<String> = Vec::new();
        if let Some(path) = &self.auth_tokens_file {
            let text = std::fs::read_to_string(path)
                .map_err(|e| anyhow::anyhow!("auth tokens file {}: {e}", path.display()))?;
            tokens.extend(
                text.lines()
                    .map(str::trim)
                    .filter(|l| !l.is_empty() && !l.starts_with('#'))
                    .map(String::from),
            );
            anyhow::ensure!(
                !tokens.is_empty(),
                "auth tokens file {} holds no token",
                path.display()
            );
        }
        if let Some(list) = &self.auth_tokens {
            tokens.extend(
                list.split(',')
                    .map(str::trim)
                    .filter(|t| !t.is_empty())
                    .map(String::from),
            );
        }
        Ok(tokens)
    }

    /// Settings for tests and embedding: loopback, ephemeral ports.
    pub fn for_tests(corrections: PathBuf) -> Self {
        let mut cfg = Self::parse_from(["rth-server"]);
        cfg.grpc_addr = "127.0.0.1:0".parse().expect("valid");
        cfg.http_addr = "127.0.0.1:0".parse().expect("valid");
        cfg.corrections = corrections;
        cfg
    }
}
