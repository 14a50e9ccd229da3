//! `rth-client`: a typed wrapper over the rth gRPC API, streaming included.
//!
//! ```no_run
//! # async fn demo() -> anyhow::Result<()> {
//! let mut client = rth_client::Client::connect("http://127.0.0.1:50051", None).await?;
//! let frame = std::fs::read("frame.png")?;
//! let step = client.step(rth_client::StepArgs::new("robot-1", "pick the red cube", frame)).await?;
//! println!("{:?} after {}", step.action, step.motion_used);
//! # Ok(()) }
//! ```

use std::collections::HashMap;
use std::sync::{Arc, Mutex};
use std::time::Duration;

use rth_proto::v1 as pb;
use rth_proto::v1::policy_client::PolicyClient;
use tonic::metadata::MetadataValue;
use tonic::transport::{Certificate, Channel, ClientTlsConfig, Identity};
use tonic::{Request, Status, Streaming};

pub use rth_proto::v1::{AsyncState, CorrectionState, QueryingMode, StepResponse};

/// What one step sends.
#[derive(Debug, Clone)]
pub struct StepArgs {
    pub session_id: String,
    pub episode_id: String,
    pub task: String,
    /// JPEG or PNG bytes.
    pub frame: Vec<u8>,
    pub mode: QueryingMode,
    pub period: u32,
    pub deadline: Option<Duration>,
    /// State to continue from; `None` sends the client's last known state of
    /// the session (see [`Client`]).
    pub resume: Option<pb::AsyncState>,
    /// The robot state when the frame was taken, in the model's
    /// `state_names` order (`GetModel`); empty sends none.
    pub state: Vec<f32>,
    /// A teleoperator's action for this step, which the server records with
    /// the frame; empty: the policy drives.
    pub operator_action: Vec<f32>,
}

impl StepArgs {
    pub fn new(session_id: &str, task: &str, frame: Vec<u8>) -> Self {
        Self {
            session_id: session_id.into(),
            episode_id: String::new(),
            task: task.into(),
            frame,
            mode: QueryingMode::Async,
            period: 0,
            deadline: None,
            resume: None,
            state: vec![],
            operator_action: vec![],
        }
    }

    fn request(self) -> pb::StepRequest {
        pb::StepRequest {
            session_id: self.session_id,
            episode_id: self.episode_id,
            task: self.task,
            frame: Some(pb::Frame {
                image: Some(pb::frame::Image::Encoded(self.frame)),
            }),
            mode: self.mode as i32,
            period: self.period.into(),
            client_time_unix_us: std::time::SystemTime::now()
                .duration_since(std::time::UNIX_EPOCH)
                .map_or(0, |d| d.as_micros() as u64),
            resume: self.resume,
            state: self.state,
            operator_action: self.operator_action,
        }
    }
}

/// The header a load balancer hashes on to keep a session on one replica
/// (deploy/nginx/rth.conf).
pub const SESSION_HEADER: &str = "x-rth-session";

/// The last reply's state of each session, shared by a client's clones.
#[derive(Clone, Default)]
struct SessionStates(Arc<Mutex<HashMap<String, pb::AsyncState>>>);

impl SessionStates {
    fn remember(&self, response: &StepResponse) {
        if let Some(state) = &response.state {
            self.0
                .lock()
                .expect("not poisoned")
                .insert(response.session_id.clone(), state.clone());
        }
    }

    fn get(&self, session_id: &str) -> Option<pb::AsyncState> {
        self.0
            .lock()
            .expect("not poisoned")
            .get(session_id)
            .cloned()
    }

    fn attach(&self, mut args: StepArgs) -> StepArgs {
        if args.resume.is_none() {
            args.resume = self.get(&args.session_id);
        }
        args
    }
}

/// The replies of [`Client::stream_steps`], in order.
pub struct StepStream {
    inner: Streaming<StepResponse>,
    states: SessionStates,
}

impl StepStream {
    pub async fn message(&mut self) -> Result<Option<StepResponse>, Status> {
        let next = self.inner.message().await?;
        if let Some(r) = &next {
            self.states.remember(r);
        }
        Ok(next)
    }
}

/// TLS for [`Client::connect_with`]: the CA that signed the server's
/// certificate, and this client's certificate for a server that checks them.
#[derive(Debug, Clone)]
pub struct TlsOptions {
    /// PEM of the CA certificate(s).
    pub ca_pem: Vec<u8>,
    /// PEM of this client's certificate chain and of its private key.
    pub identity: Option<(Vec<u8>, Vec<u8>)>,
}

impl TlsOptions {
    fn config(self) -> ClientTlsConfig {
        let config = ClientTlsConfig::new().ca_certificate(Certificate::from_pem(self.ca_pem));
        match self.identity {
            Some((cert, key)) => config.identity(Identity::from_pem(cert, key)),
            None => config,
        }
    }
}

/// A connected client; cheap to clone.
///
/// Every call about a session carries its id in the `x-rth-session` header, and
/// every step sends back the session state of its previous reply (`resume`), so
/// behind a load balancer a session that lands on another replica continues
/// where it was. A replica that already has the session ignores it.
#[derive(Clone)]
pub struct Client {
    inner: PolicyClient<Channel>,
    token: Option<MetadataValue<tonic::metadata::Ascii>>,
    states: SessionStates,
}

impl Client {
    /// Connects to `endpoint` (e.g. `http://127.0.0.1:50051`), with an optional bearer token.
    pub async fn connect(endpoint: &str, token: Option<&str>) -> anyhow::Result<Self> {
        Self::connect_with(endpoint, token, None).await
    }

    /// Connects over TLS when `tls` is given (`endpoint` then `https://...`).
    pub async fn connect_with(
        endpoint: &str,
        token: Option<&str>,
        tls: Option<TlsOptions>,
    ) -> anyhow::Result<Self> {
        let mut channel = Channel::from_shared(endpoint.to_string())?;
        if let Some(tls) = tls {
            channel = channel.tls_config(tls.config())?;
        }
        let inner = PolicyClient::new(channel.connect().await?);
        let token = token
            .map(|t| format!("Bearer {t}").parse())
            .transpose()
            .map_err(|_| anyhow::anyhow!("the token is not valid header text"))?;
        Ok(Self {
            inner,
            token,
            states: SessionStates::default(),
        })
    }

    fn request<T>(&self, message: T) -> Request<T> {
        let mut r = Request::new(message);
        if let Some(t) = &self.token {
            r.metadata_mut().insert("authorization", t.clone());
        }
        r
    }

    /// A request about `session_id`, routed by it.
    fn session_request<T>(&self, session_id: &str, message: T) -> Result<Request<T>, Status> {
        let mut r = self.request(message);
        let id = session_id
            .parse()
            .map_err(|_| Status::invalid_argument("session_id: is not valid header text"))?;
        r.metadata_mut().insert(SESSION_HEADER, id);
        Ok(r)
    }

    /// The state the last reply of `session_id` carried, if any.
    pub fn session_state(&self, session_id: &str) -> Option<pb::AsyncState> {
        self.states.get(session_id)
    }

    pub async fn step(&mut self, args: StepArgs) -> Result<StepResponse, Status> {
        let deadline = args.deadline;
        let session_id = args.session_id.clone();
        let mut r = self.session_request(&session_id, self.states.attach(args).request())?;
        if let Some(d) = deadline {
            r.set_timeout(d);
        }
        let response = self.inner.step(r).await?.into_inner();
        self.states.remember(&response);
        Ok(response)
    }

    /// Streams the steps of one session: replies come back one per request, in order.
    pub async fn stream_steps(
        &mut self,
        session_id: &str,
        steps: impl tokio_stream::Stream<Item = StepArgs> + Send + 'static,
    ) -> Result<StepStream, Status> {
        use tokio_stream::StreamExt;
        let states = self.states.clone();
        let r = self.session_request(
            session_id,
            steps.map(move |args| states.attach(args).request()),
        )?;
        Ok(StepStream {
            inner: self.inner.stream_steps(r).await?.into_inner(),
            states: self.states.clone(),
        })
    }

    pub async fn set_correction(
        &mut self,
        session_id: &str,
        motion: &str,
        expire_after_steps: u32,
        expire_after_seconds: f64,
    ) -> Result<pb::CorrectionState, Status> {
        let r = self.session_request(
            session_id,
            pb::SetCorrectionRequest {
                session_id: session_id.into(),
                motion: motion.into(),
                expire_after_steps: expire_after_steps.into(),
                expire_after_seconds,
                free_text: false,
            },
        )?;
        Ok(self.inner.set_correction(r).await?.into_inner())
    }

    pub async fn clear_correction(
        &mut self,
        session_id: &str,
    ) -> Result<pb::CorrectionState, Status> {
        let r = self.session_request(
            session_id,
            pb::ClearCorrectionRequest {
                session_id: session_id.into(),
            },
        )?;
        Ok(self.inner.clear_correction(r).await?.into_inner())
    }

    /// Records how the session's current episode ended.
    pub async fn end_episode(
        &mut self,
        session_id: &str,
        success: bool,
    ) -> Result<pb::EpisodeEnded, Status> {
        let r = self.session_request(
            session_id,
            pb::EndEpisodeRequest {
                session_id: session_id.into(),
                episode_id: String::new(),
                success,
            },
        )?;
        Ok(self.inner.end_episode(r).await?.into_inner())
    }

    pub async fn session(&mut self, session_id: &str) -> Result<pb::SessionInfo, Status> {
        let r = self.session_request(
            session_id,
            pb::GetSessionRequest {
                session_id: session_id.into(),
            },
        )?;
        Ok(self.inner.get_session(r).await?.into_inner())
    }

    pub async fn watch(&mut self, session_id: &str) -> Result<Streaming<pb::SessionEvent>, Status> {
        let r = self.session_request(
            session_id,
            pb::WatchSessionRequest {
                session_id: session_id.into(),
            },
        )?;
        Ok(self.inner.watch_session(r).await?.into_inner())
    }

    pub async fn query_motions(
        &mut self,
        frame: Vec<u8>,
        state: Vec<f32>,
        task: &str,
        top_k: u32,
    ) -> Result<Vec<pb::RankedMotion>, Status> {
        let r = self.request(pb::QueryMotionsRequest {
            frame: Some(pb::Frame {
                image: Some(pb::frame::Image::Encoded(frame)),
            }),
            task: task.into(),
            top_k,
            beam_width: 0,
            state,
        });
        Ok(self.inner.query_motions(r).await?.into_inner().motions)
    }

    pub async fn label(&mut self, actions: Vec<Vec<f32>>) -> Result<Vec<String>, Status> {
        let r = self.request(pb::LabelRequest {
            actions: actions
                .into_iter()
                .map(|values| pb::ActionVector { values })
                .collect(),
        });
        Ok(self.inner.label(r).await?.into_inner().motions)
    }

    pub async fn model(&mut self) -> Result<pb::ModelInfo, Status> {
        let r = self.request(pb::GetModelRequest {});
        Ok(self.inner.get_model(r).await?.into_inner())
    }
}
