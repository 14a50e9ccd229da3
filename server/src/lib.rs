//! `rth-server`: the network service for RT-H policies.
//!
//! A request's way through the code: wire (`grpc.rs`, `http.rs`) →
//! validation (`validation.rs`, a [`validation::ValidStep`]) → session
//! (`sessions.rs`) → querying mode (`step.rs`) → scheduler queue and model
//! thread (`engine.rs`: shared image state → prefill → continuous-batch
//! decoding) → detokenized action → response. Corrected steps are recorded
//! by `recorder.rs` before the response is sent. Metrics are declared in
//! `metrics.rs`; errors map to gRPC and HTTP codes in `error.rs`.

pub mod admission;
pub mod app;
pub mod auth;
pub mod batching;
pub mod config;
pub mod connections;
pub mod embedded;
pub mod engine;
pub mod error;
pub mod grpc;
pub mod grpc_errors;
pub mod http;
pub mod http_server;
pub mod metrics;
pub mod motion_thread;
pub mod openpi;
pub mod recorder;
pub mod sessions;
pub mod step;
pub mod tls;
pub mod validation;

use std::net::SocketAddr;
use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::Context;
use rth_proto::v1::policy_server::PolicyServer;
use tokio::net::TcpListener;
use tokio::sync::watch;

use crate::app::AppState;
use crate::auth::Auth;
use crate::config::ServerConfig;
use crate::connections::{Acceptor, Gate, GrpcConnectInfo, Protocol};
use crate::engine::{Engine, EngineConfig};
use crate::recorder::CorrectionRecorder;
use crate::sessions::SessionStore;
use crate::tls::{Served, Tls};

/// A running server: its bound addresses and a way to stop it.
pub struct RunningServer {
    pub grpc_addr: SocketAddr,
    pub http_addr: SocketAddr,
    /// Where `--openpi-addr` serves the openpi protocol, when set.
    pub openpi_addr: Option<SocketAddr>,
    pub app: Arc<AppState>,
    /// Set once gRPC health reports SERVING.
    serving: Arc<std::sync::atomic::AtomicBool>,
    shutdown: watch::Sender<bool>,
    tasks: Vec<tokio::task::JoinHandle<()>>,
}

impl RunningServer {
    /// Stops accepting requests, ends open streams, and waits (at most
    /// 10 s) for in-flight requests to finish.
    pub async fn shutdown(self) {
        let _ = self.shutdown.send(true);
        for mut t in self.tasks {
            if tokio::time::timeout(Duration::from_secs(10), &mut t)
                .await
                .is_err()
            {
                t.abort();
            }
        }
    }

    /// Waits until the model has warmed up and health reports SERVING.
    pub async fn wait_ready(&self, timeout: Duration) -> anyhow::Result<()> {
        let until = Instant::now() + timeout;
        while !self.serving.load(std::sync::atomic::Ordering::SeqCst) {
            anyhow::ensure!(
                Instant::now() < until,
                "the model did not warm up in {timeout:?}"
            );
            tokio::time::sleep(Duration::from_millis(10)).await;
        }
        Ok(())
    }
}

/// Loads the checkpoint, starts the model thread, binds both listeners and serves.
pub async fn start(config: ServerConfig) -> anyhow::Result<RunningServer> {
    let metrics = metrics::install();
    let dtype = rth_models::paligemma::parse_dtype(&config.dtype)?;
    let device = rth_models::paligemma::parse_device(&config.device)?;
    let policy = match &config.checkpoint {
        Some(dir) => rth_models::load_policy_dir_as(dir, dtype, &device),
        None if config.dtype != "f32" => Err(rth_models::ModelError::InvalidConfig(format!(
            "--dtype {} is for PaliGemma checkpoints; the embedded tabletop default runs in f32",
            config.dtype
        ))),
        None => rth_models::load_policy(&embedded::default_checkpoint(), &device),
    };
    let policy = Arc::new(policy.context("loading the checkpoint")?);
    let backend = policy.backend_info();
    tracing::info!(
        checkpoint = %policy.config.name,
        backend = backend.family,
        parameters = backend.parameters,
        dtype = backend.dtype,
        "loaded the checkpoint"
    );
    if !policy.config.trained {
        tracing::warn!(
            "checkpoint {} is UNTRAINED: its motions and actions are meaningless",
            policy.config.name
        );
    }
    let engine = Engine::start(
        policy.clone(),
        EngineConfig {
            max_batch: config.max_batch,
            max_wait: Duration::from_millis(config.max_wait_ms),
            queue_capacity: config.queue_capacity,
            max_queue_wait: Duration::from_millis(config.max_queue_wait_ms),
            motion_defer: Duration::from_millis(config.motion_defer_ms),
            threads: config.threads,
            next_motion_thread: config
                .next_motion_thread_on(rth_models::threads::default_threads()),
        },
    )?;
    let auth = Auth::new(config.tokens()?);
    if !auth.enabled() {
        let exposed = [
            Some(config.grpc_addr),
            Some(config.http_addr),
            config.openpi_addr,
        ]
        .into_iter()
        .flatten()
        .filter(|a| !a.ip().is_loopback());
        for addr in exposed {
            tracing::warn!(%addr, "listening beyond loopback with auth off: anyone who can reach it can drive the robot; set --auth-tokens-file");
        }
    }
    let mut openpi = config.openpi()?;
    if !policy.reads_state() {
        // A pixels-only model ignores the state, so a client's is not parsed either.
        openpi.keys.state.clear();
    }
    let openpi = Arc::new(openpi);
    let (shutdown, stop) = watch::channel(false);
    let app = Arc::new(AppState {
        policy,
        engine,
        sessions: SessionStore::new(
            Duration::from_secs(config.session_idle_secs),
            config.max_sessions as usize,
        ),
        recorder: CorrectionRecorder::open(&config.corrections)?,
        auth: auth.clone(),
        default_deadline: config.default_deadline(),
        allow_free_text_corrections: config.allow_free_text_corrections,
        max_body_bytes: config.max_body_bytes,
        stopping: stop.clone(),
    });
    let grpc_listener = TcpListener::bind(config.grpc_addr)
        .await
        .with_context(|| format!("binding gRPC on {}", config.grpc_addr))?;
    let http_listener = TcpListener::bind(config.http_addr)
        .await
        .with_context(|| format!("binding HTTP on {}", config.http_addr))?;
    let grpc_addr = grpc_listener.local_addr()?;
    let http_addr = http_listener.local_addr()?;
    let openpi_listener = match config.openpi_addr {
        Some(addr) => Some(
            TcpListener::bind(addr)
                .await
                .with_context(|| format!("binding openpi on {addr}"))?,
        ),
        None => None,
    };
    let openpi_addr = openpi_listener
        .as_ref()
        .map(TcpListener::local_addr)
        .transpose()?;

    let (health, health_service) = tonic_health::server::health_reporter();
    // Both reflection versions: grpcurl 1.8 speaks v1alpha, newer tools v1.
    let reflection = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(rth_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1()?;
    let reflection_alpha = tonic_reflection::server::Builder::configure()
        .register_encoded_file_descriptor_set(rth_proto::v1::FILE_DESCRIPTOR_SET)
        .register_encoded_file_descriptor_set(tonic_health::pb::FILE_DESCRIPTOR_SET)
        .build_v1alpha()?;
    let grpc_auth = auth.clone();
    let policy_service = tonic::service::interceptor::InterceptedService::new(
        PolicyServer::new(grpc::GrpcService { app: app.clone() })
            .max_decoding_message_size(config.max_body_bytes),
        move |req: tonic::Request<()>| {
            let header = req
                .metadata()
                .get("authorization")
                .and_then(|v| v.to_str().ok());
            if grpc_auth.allows(header) {
                Ok(req)
            } else {
                Err(tonic::Status::from(error::ServeError::Unauthenticated))
            }
        },
    );
    let gate = Gate::new(config.connection_limits());
    let protocol = config.protocol_limits();
    let tls = config
        .tls_files()?
        .map(|files| Tls::load(&files))
        .transpose()?;
    let grpc_connections = accepted_stream(
        Acceptor::new(grpc_listener, gate.clone(), Protocol::Grpc, "grpc"),
        tls.clone(),
        stop.clone(),
    );
    let grpc_stop = stop.clone();
    let grpc_task = tokio::spawn(async move {
        let served = tonic::transport::Server::builder()
            .http2_keepalive_interval(Some(protocol.keepalive_interval))
            .http2_keepalive_timeout(Some(protocol.keepalive_timeout))
            .max_concurrent_streams(protocol.max_concurrent_streams)
            .layer(tonic::service::InterceptorLayer::new(mark_first_request))
            .layer(grpc_errors::GrpcErrorLayer)
            .add_service(health_service)
            .add_service(reflection)
            .add_service(reflection_alpha)
            .add_service(policy_service)
            .serve_with_incoming_shutdown(grpc_connections, http_server::stopped(grpc_stop))
            .await;
        if let Err(e) = served {
            tracing::error!("gRPC server failed: {e}");
        }
    });
    let body_timeout = Duration::from_secs(config.body_read_timeout_secs);
    let router = http::router(app.clone(), metrics, openpi.clone(), body_timeout);
    let http = Acceptor::new(http_listener, gate.clone(), Protocol::Http, "http");
    let mut tasks = vec![http_server::serve(
        http,
        router,
        protocol,
        tls.clone(),
        stop.clone(),
    )];
    if let Some(listener) = openpi_listener {
        let router = http::openpi_root_router(app.clone(), openpi);
        let openpi = Acceptor::new(listener, gate, Protocol::Http, "openpi");
        tasks.push(http_server::serve(
            openpi,
            router,
            protocol,
            tls.clone(),
            stop.clone(),
        ));
    }
    // Health turns SERVING once the model has warmed up.
    health
        .set_not_serving::<PolicyServer<grpc::GrpcService>>()
        .await;
    let serving = Arc::new(std::sync::atomic::AtomicBool::new(false));
    let serving_flag = serving.clone();
    let ready_app = app.clone();
    let health_task = tokio::spawn(async move {
        let became_ready = async {
            while !ready_app.engine.is_ready() {
                tokio::time::sleep(Duration::from_millis(20)).await;
            }
        };
        tokio::select! {
            _ = became_ready => {
                health.set_serving::<PolicyServer<grpc::GrpcService>>().await;
                serving_flag.store(true, std::sync::atomic::Ordering::SeqCst);
            }
            _ = ready_app.stopped() => {}
        }
    });
    // Sessions idle past their timeout are dropped.
    let sweep_app = app.clone();
    let mut sweep_stop = stop.clone();
    let sweep_task = tokio::spawn(async move {
        let mut tick = tokio::time::interval(Duration::from_secs(5));
        loop {
            tokio::select! {
                _ = tick.tick() => {
                    let gone = sweep_app.sessions.expire_idle(Instant::now());
                    if gone > 0 {
                        tracing::info!("expired {gone} idle sessions");
                    }
                }
                _ = sweep_stop.wait_for(|s| *s) => break,
            }
        }
    });
    tasks.extend([grpc_task, health_task, sweep_task]);
    tracing::info!(%grpc_addr, %http_addr, ?openpi_addr, "serving");
    Ok(RunningServer {
        grpc_addr,
        http_addr,
        openpi_addr,
        app,
        serving,
        shutdown,
        tasks,
    })
}

/// The connections `acceptor` admits, as the stream tonic serves, until
/// stop. TLS handshakes run on tasks of their own, so a slow one holds up
/// no other connection.
fn accepted_stream(
    mut acceptor: Acceptor,
    tls: Option<Tls>,
    stop: watch::Receiver<bool>,
) -> tokio_stream::wrappers::ReceiverStream<std::io::Result<Served>> {
    let (tx, rx) = tokio::sync::mpsc::channel(1);
    tokio::spawn(async move {
        loop {
            let (connection, _) = tokio::select! {
                admitted = acceptor.accept() => admitted,
                _ = http_server::stopped(stop.clone()) => break,
            };
            let Some(tls) = tls.clone() else {
                if tx.send(Ok(Served::Plain(connection))).await.is_err() {
                    break;
                }
                continue;
            };
            let tx = tx.clone();
            tokio::spawn(async move {
                match tls::establish(connection, Some(&tls), Protocol::Grpc).await {
                    Ok(served) => {
                        let _ = tx.send(Ok(served)).await;
                    }
                    Err(e) => tracing::debug!("gRPC connection not established: {e}"),
                }
            });
        }
    });
    tokio_stream::wrappers::ReceiverStream::new(rx)
}

/// Tells a gRPC connection's watchdog that a whole request has arrived.
fn mark_first_request(request: tonic::Request<()>) -> Result<tonic::Request<()>, tonic::Status> {
    if let Some(info) = request.extensions().get::<GrpcConnectInfo>() {
        info.first_request.seen();
    }
    Ok(request)
}
