//! Server configuration: command-line flags, each with an environment-variable fallback.

use std::net::SocketAddr;
use std::path::PathBuf;
use std::time::Duration;

use clap::{Parser, ValueEnum};

#[derive(Debug, Clone, Copy, PartialEq, Eq, ValueEnum)]
pub enum NextMotionThread {
    Auto,
    On,
    Off,
}

#[derive(Debug, Clone, Parser)]
#[command(name = "rth-server", about = "Serve an RT-H policy over gRPC and HTTP")]
pub struct ServerConfig {
    /// gRPC listen address.
    #[arg(long, env = "RTH_GRPC_ADDR", default_value = "127.0.0.1:50051")]
    pub grpc_addr: SocketAddr,
    /// HTTP (JSON, metrics, health) listen address.
    #[arg(long, env = "RTH_HTTP_ADDR", default_value = "127.0.0.1:8080")]
    pub http_addr: SocketAddr,
    /// Checkpoint directory: rth's tabletop format, or PaliGemma's Hugging
    /// Face files with an `rth.json`; the embedded trained `rth-tabletop` when unset.
    #[arg(long, env = "RTH_CHECKPOINT")]
    pub checkpoint: Option<PathBuf>,
    /// Weight dtype: f32, or bf16 / f16 for a PaliGemma checkpoint.
    #[arg(long, env = "RTH_DTYPE", default_value = "f32", value_parser = ["f32", "bf16", "f16"])]
    pub dtype: String,
    /// Where the model runs: cpu, or cuda / metal in a build with that feature.
    #[arg(long, env = "RTH_DEVICE", default_value = "cpu", value_parser = ["cpu", "cuda", "metal"])]
    pub device: String,
    /// Model threads (RAYON_NUM_THREADS is set to this).
    #[arg(long, env = "RTH_MODEL_THREADS", default_value_t = 1)]
    pub threads: usize,
    /// Most live queries decoded together (an async robot can have two live:
    /// its action and its previous step's next-step motion).
    #[arg(long, env = "RTH_MAX_BATCH", default_value_t = 128)]
    pub max_batch: usize,
    /// Longest an idle model waits for a batch to form, in milliseconds; it
    /// waits only while steps have lately been arriving closer together than
    /// this (a lone robot's step starts at once).
    #[arg(long, env = "RTH_MAX_WAIT_MS", default_value_t = 2)]
    pub max_wait_ms: u64,
    /// Longest an async step's next-step motion query stays out of the decode
    /// batch while action rows decode, in milliseconds; it joins sooner when
    /// nothing else is decoding or when its session's next step needs it.
    #[arg(long, env = "RTH_MOTION_DEFER_MS", default_value_t = 20)]
    pub motion_defer_ms: u64,
    /// Where async steps' next-step motion queries run: `on` a thread of
    /// their own beside the model threads, `off` on the model thread (deferred
    /// as `--motion-defer-ms` says), `auto` on their own thread when the
    /// machine has a core more than `--threads`.
    #[arg(long, env = "RTH_NEXT_MOTION_THREAD", value_enum, default_value_t = NextMotionThread::Auto)]
    pub next_motion_thread: NextMotionThread,
    /// Frame jobs that may wait for the model; beyond this requests get
    /// RESOURCE_EXHAUSTED / 429.
    #[arg(long, env = "RTH_QUEUE_CAPACITY", default_value_t = 256)]
    pub queue_capacity: usize,
    /// A step expected to wait longer than this for the model (from the work
    /// ahead of it and the measured cost per query) is refused at once with
    /// RESOURCE_EXHAUSTED / 429 and the expected drain time as retry hint, in
    /// milliseconds; so is one that would miss its own deadline. Waiting
    /// behind the same session's earlier steps, or for the previous step's
    /// motion, uses it up too.
    #[arg(long, env = "RTH_MAX_QUEUE_WAIT_MS", default_value_t = 250, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_queue_wait_ms: u64,
    /// Deadline of a request that sets none, in milliseconds.
    #[arg(long, env = "RTH_DEFAULT_DEADLINE_MS", default_value_t = 2000)]
    pub default_deadline_ms: u64,
    /// Sessions idle longer than this are dropped, in seconds.
    #[arg(long, env = "RTH_SESSION_IDLE_SECS", default_value_t = 600)]
    pub session_idle_secs: u64,
    /// Most live sessions; a step, correction or watch for a new one beyond
    /// this gets RESOURCE_EXHAUSTED / 429.
    #[arg(long, env = "RTH_MAX_SESSIONS", default_value_t = 10_000, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_sessions: u64,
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
    /// Most open TCP connections over all listeners; the ones beyond get a
    /// 503 (HTTP) or GOAWAY (gRPC) naming this flag. Keep it below the
    /// process's open-file limit (`ulimit -n`).
    #[arg(long, env = "RTH_MAX_CONNECTIONS", default_value_t = 512, value_parser = clap::value_parser!(u64).range(1..))]
    pub max_connections: u64,
    /// A connection that neither sends nor receives a byte for this long is
    /// closed, in seconds (HTTP/2 keep-alive pings count, so live gRPC
    /// channels and watches stay open).
    #[arg(long, env = "RTH_IDLE_TIMEOUT_SECS", default_value_t = 120, value_parser = clap::value_parser!(u64).range(1..))]
    pub idle_timeout_secs: u64,
    /// A connection must send its first whole request (headers, or the
    /// HTTP/2 preface and a request) within this many seconds of connecting.
    #[arg(long, env = "RTH_FIRST_REQUEST_TIMEOUT_SECS", default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..))]
    pub first_request_timeout_secs: u64,
    /// HTTP/1.1 request headers must arrive within this many seconds.
    #[arg(long, env = "RTH_HEADER_READ_TIMEOUT_SECS", default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub header_read_timeout_secs: u64,
    /// An HTTP request body must arrive whole within this many seconds of
    /// its headers, or the request gets 408.
    #[arg(long, env = "RTH_BODY_READ_TIMEOUT_SECS", default_value_t = 30, value_parser = clap::value_parser!(u64).range(1..))]
    pub body_read_timeout_secs: u64,
    /// HTTP/2 (gRPC and h2c): ping a connection silent for this many seconds.
    #[arg(long, env = "RTH_HTTP2_KEEPALIVE_SECS", default_value_t = 20, value_parser = clap::value_parser!(u64).range(1..))]
    pub http2_keepalive_secs: u64,
    /// HTTP/2: close the connection when a ping goes unanswered this many seconds.
    #[arg(long, env = "RTH_HTTP2_KEEPALIVE_TIMEOUT_SECS", default_value_t = 10, value_parser = clap::value_parser!(u64).range(1..))]
    pub http2_keepalive_timeout_secs: u64,
    /// HTTP/2: requests one connection may have in flight at once.
    #[arg(long, env = "RTH_MAX_CONCURRENT_STREAMS", default_value_t = 128, value_parser = clap::value_parser!(u32).range(1..))]
    pub max_concurrent_streams: u32,
    /// File with one accepted bearer token per line; enables auth.
    #[arg(long, env = "RTH_AUTH_TOKENS_FILE")]
    pub auth_tokens_file: Option<PathBuf>,
    /// Comma-separated accepted bearer tokens; enables auth. A token given as
    /// this flag is visible to every local user in /proc/PID/cmdline: prefer
    /// --auth-tokens-file or the environment variable.
    #[arg(long, env = "RTH_AUTH_TOKENS", hide_env_values = true)]
    pub auth_tokens: Option<String>,
    /// Serve every listener over TLS with this certificate chain (PEM, leaf
    /// first); needs --tls-key.
    #[arg(long, env = "RTH_TLS_CERT")]
    pub tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM: PKCS#8, PKCS#1 or SEC1).
    #[arg(long, env = "RTH_TLS_KEY")]
    pub tls_key: Option<PathBuf>,
    /// Require client certificates signed by a CA in this PEM file (mutual
    /// TLS for robot fleets); needs --tls-cert.
    #[arg(long, env = "RTH_TLS_CLIENT_CA")]
    pub tls_client_ca: Option<PathBuf>,
    /// Also serve the openpi websocket protocol alone on this address, at the
    /// root path where openpi clients connect (it is always at `/v1/openpi`
    /// on the HTTP address).
    #[arg(long, env = "RTH_OPENPI_ADDR")]
    pub openpi_addr: Option<SocketAddr>,
    /// Observation keys that may hold the camera frame, tried in order; a `/`
    /// also reaches into nested dicts (`images/cam_high`).
    #[arg(
        long,
        env = "RTH_OPENPI_IMAGE_KEYS",
        value_delimiter = ',',
        default_value = "observation/image,image"
    )]
    pub openpi_image_key: Vec<String>,
    /// Observation key of the task instruction.
    #[arg(long, env = "RTH_OPENPI_PROMPT_KEY", default_value = "prompt")]
    pub openpi_prompt_key: String,
    /// Observation keys that may hold the robot state, tried in order (read
    /// by a checkpoint with `state_names`).
    #[arg(
        long,
        env = "RTH_OPENPI_STATE_KEYS",
        value_delimiter = ',',
        default_value = "observation/state,state"
    )]
    pub openpi_state_key: Vec<String>,
    /// Querying mode of openpi steps whose observation names no `mode`
    /// (async, sync or flat); empty: the checkpoint's default (sync for one
    /// trained with `--motion-target current`, else async).
    #[arg(long, env = "RTH_OPENPI_MODE", default_value = "")]
    pub openpi_mode: String,
}

impl ServerConfig {
    /// Whether next-step motions get a thread of their own, on a machine with `cores`.
    pub fn next_motion_thread_on(&self, cores: usize) -> bool {
        match self.next_motion_thread {
            NextMotionThread::On => true,
            NextMotionThread::Off => false,
            NextMotionThread::Auto => cores > self.threads,
        }
    }

    pub fn default_deadline(&self) -> Duration {
        Duration::from_millis(self.default_deadline_ms)
    }

    pub fn connection_limits(&self) -> crate::connections::ConnectionLimits {
        crate::connections::ConnectionLimits {
            max_connections: self.max_connections as usize,
            idle_timeout: Duration::from_secs(self.idle_timeout_secs),
            first_request_timeout: Duration::from_secs(self.first_request_timeout_secs),
        }
    }

    pub fn protocol_limits(&self) -> crate::http_server::ProtocolLimits {
        crate::http_server::ProtocolLimits {
            header_read_timeout: Duration::from_secs(self.header_read_timeout_secs),
            keepalive_interval: Duration::from_secs(self.http2_keepalive_secs),
            keepalive_timeout: Duration::from_secs(self.http2_keepalive_timeout_secs),
            max_concurrent_streams: self.max_concurrent_streams,
        }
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

    /// How the openpi endpoint reads observations.
    pub fn openpi(&self) -> anyhow::Result<crate::openpi::OpenpiConfig> {
        let keys = |list: &[String]| -> Vec<String> {
            list.iter()
                .map(|k| k.trim().to_string())
                .filter(|k| !k.is_empty())
                .collect()
        };
        let image = keys(&self.openpi_image_key);
        anyhow::ensure!(
            !image.is_empty(),
            "--openpi-image-key: name at least one key"
        );
        let prompt = self.openpi_prompt_key.trim().to_string();
        anyhow::ensure!(!prompt.is_empty(), "--openpi-prompt-key: must not be empty");
        // No period flag: fixed_frequency is refused here, and an observation
        // can still ask for it with its own mode and period.
        let mode = crate::validation::Mode::parse_requested(&self.openpi_mode, 0).map_err(|e| {
            anyhow::anyhow!(
                "--openpi-mode: {e} (use async, sync or flat; an observation may send \
                     mode fixed_frequency with its period)"
            )
        })?;
        Ok(crate::openpi::OpenpiConfig {
            keys: crate::openpi::codec::ObservationKeys {
                image,
                prompt,
                state: keys(&self.openpi_state_key),
            },
            mode,
        })
    }

    /// The TLS files, when TLS is on; the flags must come as a set.
    pub fn tls_files(&self) -> anyhow::Result<Option<crate::tls::TlsFiles>> {
        match (&self.tls_cert, &self.tls_key) {
            (Some(cert), Some(key)) => Ok(Some(crate::tls::TlsFiles {
                cert: cert.clone(),
                key: key.clone(),
                client_ca: self.tls_client_ca.clone(),
            })),
            (None, None) => {
                anyhow::ensure!(
                    self.tls_client_ca.is_none(),
                    "--tls-client-ca: needs --tls-cert and --tls-key (client certificates are checked only over TLS)"
                );
                Ok(None)
            }
            (Some(_), None) => anyhow::bail!("--tls-cert: needs --tls-key"),
            (None, Some(_)) => anyhow::bail!("--tls-key: needs --tls-cert"),
        }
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
