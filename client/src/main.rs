//! `rth-client`: step frames, correct and watch sessions, query motions and
//! labels, and read model info from a running rth server. Prints JSON.

use std::path::PathBuf;

use anyhow::{Context, Result};
use clap::{Parser, Subcommand};
use rth_client::{Client, QueryingMode, StepArgs, StepResponse, TlsOptions};
use serde_json::{json, Value};

#[derive(Parser)]
#[command(name = "rth-client", about = "Talk to an rth policy server over gRPC")]
struct Cli {
    #[arg(long, env = "RTH_SERVER", default_value = "http://127.0.0.1:50051")]
    server: String,
    /// Bearer token, when the server requires one.
    #[arg(long, env = "RTH_TOKEN", hide_env_values = true)]
    token: Option<String>,
    /// PEM of the CA that signed the server's certificate: connect over TLS
    /// (`--server https://...`).
    #[arg(long, env = "RTH_TLS_CA")]
    tls_ca: Option<PathBuf>,
    /// With --tls-ca: this client's certificate (PEM), for a server started
    /// with --tls-client-ca.
    #[arg(long, env = "RTH_TLS_CERT", requires = "tls_key")]
    tls_cert: Option<PathBuf>,
    /// The private key of --tls-cert (PEM).
    #[arg(long, env = "RTH_TLS_KEY", requires = "tls_cert")]
    tls_key: Option<PathBuf>,
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Step one image and print the action.
    Step {
        #[arg(long)]
        session: String,
        #[arg(long)]
        task: String,
        #[arg(long)]
        image: PathBuf,
        /// The robot state, comma-separated, for a model that reads one
        /// (`rth-cli model` lists its state_names).
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        state: Vec<f32>,
        /// async, sync, fixed_frequency or flat.
        #[arg(long, default_value = "async")]
        mode: String,
        #[arg(long, default_value_t = 0)]
        period: u32,
    },
    /// Stream every .png/.jpg in a folder (sorted by name) as one session's steps.
    Stream {
        #[arg(long)]
        session: String,
        #[arg(long)]
        task: String,
        #[arg(long)]
        frames: PathBuf,
        /// The robot state of each frame: one comma-separated line per frame,
        /// in name order, for a model that reads one.
        #[arg(long)]
        states: Option<PathBuf>,
        #[arg(long, default_value = "async")]
        mode: String,
    },
    /// Set a correction: the session's action queries use this motion.
    Correct {
        #[arg(long)]
        session: String,
        #[arg(long)]
        motion: String,
        #[arg(long, default_value_t = 0)]
        steps: u32,
        #[arg(long, default_value_t = 0.0)]
        seconds: f64,
    },
    /// Clear a session's correction.
    Clear {
        #[arg(long)]
        session: String,
    },
    /// Print a session's state.
    Session {
        #[arg(long)]
        session: String,
    },
    /// Print every step of a session as it happens (one JSON line each).
    Watch {
        #[arg(long)]
        session: String,
    },
    /// Top-k motions for an image and task.
    Motions {
        #[arg(long)]
        task: String,
        #[arg(long)]
        image: PathBuf,
        /// The robot state, comma-separated, as for `step`.
        #[arg(long, value_delimiter = ',', allow_hyphen_values = true)]
        state: Vec<f32>,
        #[arg(long, default_value_t = 5)]
        top_k: u32,
    },
    /// Label action vectors given as JSON arrays, e.g. '[0,0.04,0,0,0,0,0,0.5]'.
    Label { actions: Vec<String> },
    /// Print the loaded checkpoint's info.
    Model,
}

fn mode(name: &str) -> Result<QueryingMode> {
    Ok(match name {
        "async" => QueryingMode::Async,
        "sync" => QueryingMode::Sync,
        "fixed_frequency" => QueryingMode::FixedFrequency,
        "flat" => QueryingMode::Flat,
        other => anyhow::bail!("unknown mode {other:?}; use async, sync, fixed_frequency or flat"),
    })
}

fn step_json(r: &StepResponse) -> Value {
    let action: serde_json::Map<String, Value> = r
        .action
        .iter()
        .map(|a| (a.name.clone(), json!(a.value)))
        .collect();
    let t = r.timings.clone().unwrap_or_default();
    json!({
        "session_id": r.session_id,
        "step_index": r.step_index,
        "action": action,
        "action_tokens": r.action_tokens,
        "motion_used": r.motion_used,
        "predicted_motion": r.predicted_motion,
        "correction_active": r.correction_active,
        "timings": {
            "queue_wait_ms": t.queue_wait_ms, "model_ms": t.model_ms, "total_ms": t.total_ms,
            "batch_sizes": t.batch_sizes, "model_rounds": t.model_rounds,
        },
    })
}

fn read(path: &PathBuf) -> Result<Vec<u8>> {
    std::fs::read(path).with_context(|| format!("reading {}", path.display()))
}

/// One robot state per non-empty line of `path`, for `frames` frames.
fn read_states(path: &PathBuf, frames: usize) -> Result<Vec<Vec<f32>>> {
    let text =
        std::fs::read_to_string(path).with_context(|| format!("reading {}", path.display()))?;
    let states = text
        .lines()
        .enumerate()
        .filter(|(_, line)| !line.trim().is_empty())
        .map(|(i, line)| {
            line.split(',')
                .map(|v| v.trim().parse::<f32>())
                .collect::<Result<Vec<f32>, _>>()
                .with_context(|| {
                    format!(
                        "{} line {}: not comma-separated numbers",
                        path.display(),
                        i + 1
                    )
                })
        })
        .collect::<Result<Vec<_>>>()?;
    anyhow::ensure!(
        states.len() == frames,
        "{}: {} states for {frames} frames",
        path.display(),
        states.len()
    );
    Ok(states)
}

#[tokio::main]
async fn main() -> Result<()> {
    // SAFETY: restores SIGPIPE's default (Rust starts with it ignored), so `rth-client … | head`
    // ends quietly as other Unix tools do instead of panicking in println!.
    #[cfg(unix)]
    unsafe {
        libc::signal(libc::SIGPIPE, libc::SIG_DFL);
    }
    let cli = Cli::parse();
    let tls = match (&cli.tls_ca, &cli.tls_cert, &cli.tls_key) {
        (Some(ca), cert, key) => Some(TlsOptions {
            ca_pem: read(ca)?,
            identity: match (cert, key) {
                (Some(cert), Some(key)) => Some((read(cert)?, read(key)?)),
                _ => None,
            },
        }),
        (None, None, None) => None,
        (None, _, _) => anyhow::bail!("--tls-cert and --tls-key need --tls-ca (the server's CA)"),
    };
    let mut client = Client::connect_with(&cli.server, cli.token.as_deref(), tls)
        .await
        .with_context(|| format!("connecting to {}", cli.server))?;
    match cli.command {
        Command::Step {
            session,
            task,
            image,
            state,
            mode: m,
            period,
        } => {
            let mut args = StepArgs::new(&session, &task, read(&image)?);
            args.state = state;
            args.mode = mode(&m)?;
            args.period = period;
            println!("{}", step_json(&client.step(args).await?));
        }
        Command::Stream {
            session,
            task,
            frames,
            states,
            mode: m,
        } => {
            let mut paths: Vec<PathBuf> = std::fs::read_dir(&frames)
                .with_context(|| format!("listing {}", frames.display()))?
                .filter_map(|e| e.ok().map(|e| e.path()))
                .filter(|p| {
                    matches!(
                        p.extension().and_then(|e| e.to_str()),
                        Some("png" | "jpg" | "jpeg")
                    )
                })
                .collect();
            paths.sort();
            anyhow::ensure!(
                !paths.is_empty(),
                "no .png or .jpg frames in {}",
                frames.display()
            );
            let mode = mode(&m)?;
            let mut states = match &states {
                Some(file) => read_states(file, paths.len())?,
                None => vec![],
            }
            .into_iter();
            let steps = paths
                .iter()
                .map(|p| {
                    let mut a = StepArgs::new(&session, &task, read(p)?);
                    a.mode = mode;
                    a.state = states.next().unwrap_or_default();
                    Ok(a)
                })
                .collect::<Result<Vec<_>>>()?;
            let mut responses = client
                .stream_steps(&session, tokio_stream::iter(steps))
                .await?;
            while let Some(r) = responses.message().await? {
                println!("{}", step_json(&r));
            }
        }
        Command::Correct {
            session,
            motion,
            steps,
            seconds,
        } => {
            let c = client
                .set_correction(&session, &motion, steps, seconds)
                .await?;
            println!(
                "{}",
                json!({"session_id": c.session_id, "active": c.active, "motion": c.motion, "steps_left": c.steps_left, "seconds_left": c.seconds_left})
            );
        }
        Command::Clear { session } => {
            let c = client.clear_correction(&session).await?;
            println!(
                "{}",
                json!({"session_id": c.session_id, "active": c.active})
            );
        }
        Command::Session { session } => {
            let s = client.session(&session).await?;
            let c = s.correction.unwrap_or_default();
            println!(
                "{}",
                json!({"session_id": s.session_id, "episode_id": s.episode_id, "task": s.task, "step_index": s.step_index, "next_motion": s.next_motion, "correction": {"active": c.active, "motion": c.motion}})
            );
        }
        Command::Watch { session } => {
            let mut events = client.watch(&session).await?;
            while let Some(e) = events.message().await? {
                let action: serde_json::Map<String, Value> = e
                    .action
                    .iter()
                    .map(|a| (a.name.clone(), json!(a.value)))
                    .collect();
                println!(
                    "{}",
                    json!({"snapshot": e.snapshot, "step_index": e.step_index, "predicted_motion": e.predicted_motion, "motion_used": e.motion_used, "correction_active": e.correction_active, "action": action})
                );
            }
        }
        Command::Motions {
            task,
            image,
            state,
            top_k,
        } => {
            let ranked = client
                .query_motions(read(&image)?, state, &task, top_k)
                .await?;
            let out: Vec<Value> = ranked
                .iter()
                .map(|m| json!({"motion": m.motion, "log_prob": m.log_prob}))
                .collect();
            println!("{}", json!({ "motions": out }));
        }
        Command::Label { actions } => {
            let vectors = actions
                .iter()
                .map(|a| {
                    serde_json::from_str::<Vec<f32>>(a)
                        .with_context(|| format!("{a:?} is not a JSON array of numbers"))
                })
                .collect::<Result<Vec<_>>>()?;
            println!("{}", json!({ "motions": client.label(vectors).await? }));
        }
        Command::Model => {
            let m = client.model().await?;
            let dims: Vec<Value> = m
                .action_space
                .iter()
                .map(|d| json!({"name": d.name, "low": d.low, "high": d.high}))
                .collect();
            println!(
                "{}",
                json!({"name": m.name, "trained": m.trained.unwrap_or(false), "training": m.training, "action_space": dims, "image_size": m.image_size, "state_names": m.state_names})
            );
        }
    }
    Ok(())
}
