//! The model thread ("engine"): owns the batching loop. Request handlers send
//! [`FrameJob`]s over a bounded queue and await a oneshot reply; the loop
//!
//! 1. waits for work (when idle, up to `max_wait` for a batch to form, and
//!    only when jobs have lately arrived closer together than that: see
//!    [`crate::batching`]),
//! 2. drops jobs whose deadline passed or whose caller has gone, counted,
//!    before they cost a round (and a gone caller's queries between decode steps),
//! 3. encodes each new frame once (the shared image state of all its queries),
//! 4. prefills all new queries together; a motion query that carries a draft
//!    (its session's last motion) is checked against it in one decoder pass
//!    and, if the draft is what it would decode, is done without a decode
//!    step; the rest join the live decode batch,
//! 5. runs one decode step for every live query; a job whose first queries
//!    finish and that has a follow-up (the action query of a motion-first
//!    step) prefills it over the same image state and joins it at once; a job
//!    whose queries are all done is answered,
//!
//! and pulls newly queued jobs in between decode steps once the live step
//! rows (queries whose job's reply waits on them) have finished: encoding a
//! new frame costs as much as a dozen decode steps, and every live row would
//! wait through it (see [`crate::batching`], "Step rows first").
//! An asynchronous step's next-step motion is answered separately, on its own
//! channel: the step's reply goes out as soon as its action is decoded. The
//! motion query goes to the next-motion thread ([`crate::motion_thread`]) as
//! soon as its frame is encoded, or, with that thread off, is deferred on
//! this one (see [`crate::batching::release`]).
//! Every batch formation is counted with its reason.

use std::collections::{HashMap, VecDeque};
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, TryRecvError, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::Tensor;
use rth_models::backend::{ImageState, PrefilledQuery};
use rth_models::decoding::{verify_motion_drafts, GreedyBatch, MotionDraft, QueryKind};
use rth_models::policy::RankedMotion;
use rth_models::threads::model_thread_pool;
use rth_models::{Policy, PrefillItem};
use tokio::sync::oneshot;

use crate::admission::{Admission, Admitted};
use crate::batching::{self, ArrivalGaps};
use crate::error::ServeError;
use crate::metrics as m;
use crate::motion_thread::MotionThread;

#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// Most live queries in one decode batch.
    pub max_batch: usize,
    /// Longest an idle engine waits for more work to form a batch.
    pub max_wait: Duration,
    /// Frame jobs that may wait in the queue.
    pub queue_capacity: usize,
    /// A frame job expected to wait longer than this for the model is refused.
    pub max_queue_wait: Duration,
    /// Longest a deferred next-step motion waits for step rows to clear.
    pub motion_defer: Duration,
    pub threads: usize,
    /// Decode next-step motions on a thread of their own
    /// ([`crate::motion_thread`]) instead of deferring them on this one.
    pub next_motion_thread: bool,
}

/// One query of a frame job.
pub struct QuerySpec {
    pub kind: QueryKind,
    pub prompt: Vec<u32>,
    /// A motion query's likely phrase (its session's last motion), checked in
    /// one decoder pass before the query decodes token by token; it never
    /// changes the result (see [`rth_models::decoding::verify_motion_drafts`]).
    pub draft: Option<Vec<u32>>,
}

/// Builds a job's second queries from the tokens of its first ones.
pub type FollowUp = Box<dyn FnOnce(&[Vec<u32>]) -> Result<Vec<QuerySpec>, ServeError> + Send>;

/// An asynchronous step's next-step motion query: decoded after the step is
/// answered, over the same image state, and answered on `reply`.
pub struct NextMotion {
    pub prompt: Vec<u32>,
    /// As [`QuerySpec::draft`].
    pub draft: Option<Vec<u32>>,
    /// Set when the session's next step is waiting for this motion.
    pub wanted: Arc<AtomicBool>,
    pub reply: oneshot::Sender<Result<Vec<u32>, ServeError>>,
}

/// A frame and the queries to run over it, sharing one image encoding.
pub struct FrameJob {
    pub pixels: Tensor,
    /// The robot state the frame was taken in (empty for a pixels-only model).
    pub state: Vec<f32>,
    pub queries: Vec<QuerySpec>,
    /// Queries that run over the same frame once `queries` are decoded,
    /// without queueing again; their tokens follow in the result.
    pub follow_up: Option<FollowUp>,
    pub next_motion: Option<NextMotion>,
    pub deadline: Instant,
    /// How long its step had already waited when the job was made (behind
    /// its session's earlier steps, for its previous step's motion); it
    /// counts against the queue-wait limit.
    pub waited: Duration,
}

impl FrameJob {
    pub fn new(
        pixels: Tensor,
        state: Vec<f32>,
        queries: Vec<QuerySpec>,
        deadline: Instant,
    ) -> Self {
        Self {
            pixels,
            state,
            queries,
            follow_up: None,
            next_motion: None,
            deadline,
            waited: Duration::ZERO,
        }
    }

    /// Query rows it will cost the model thread (a follow-up counted as
    /// one; its next motion too, unless that goes to the next-motion thread).
    fn rows(&self, motions_elsewhere: bool) -> usize {
        self.queries.len()
            + usize::from(self.follow_up.is_some())
            + usize::from(self.next_motion.is_some() && !motions_elsewhere)
    }
}

/// Results of a frame job, one token list per query (the follow-up's after
/// the first ones), in order.
#[derive(Debug, Clone)]
pub struct FrameResult {
    pub tokens: Vec<Vec<u32>>,
    pub queue_wait: Duration,
    pub model_time: Duration,
    /// Largest decode batch each query ran in.
    pub batch_sizes: Vec<u32>,
    /// Decoding rounds one after another: 2 with a follow-up.
    pub rounds: u32,
}

struct BeamJob {
    pixels: Tensor,
    state: Vec<f32>,
    task: String,
    beam_width: usize,
    top_k: usize,
    reply: oneshot::Sender<Result<Vec<RankedMotion>, ServeError>>,
}

enum Job {
    Frame {
        job: FrameJob,
        enqueued: Instant,
        reply: oneshot::Sender<Result<FrameResult, ServeError>>,
    },
    Beam(BeamJob),
}

impl Job {
    fn rows(&self, motions_elsewhere: bool) -> usize {
        match self {
            Job::Frame { job, .. } => job.rows(motions_elsewhere),
            Job::Beam(_) => 0,
        }
    }
}

/// Handle to the model thread; cheap to clone.
#[derive(Clone)]
pub struct Engine {
    tx: mpsc::SyncSender<Job>,
    depth: Arc<AtomicUsize>,
    ready: Arc<AtomicBool>,
    admission: Arc<Admission>,
    arrivals: Arc<ArrivalGaps>,
    motions_elsewhere: bool,
}

fn overloaded(retry_after: Duration) -> ServeError {
    metrics::counter!(m::REJECTED_OVERLOAD).increment(1);
    ServeError::Overloaded {
        retry_after_ms: (retry_after.as_millis() as u64).max(1),
    }
}

fn dropped_job() -> ServeError {
    ServeError::Internal("the model thread dropped a job".into())
}

impl Engine {
    /// Starts the model thread, which warms the model up and then serves.
    pub fn start(policy: Arc<Policy>, config: EngineConfig) -> anyhow::Result<Self> {
        anyhow::ensure!(
            config.max_batch >= 2,
            "max batch must be at least 2 (one async step has two queries)"
        );
        anyhow::ensure!(
            config.queue_capacity >= 1,
            "queue capacity must be at least 1"
        );
        let pool = model_thread_pool(config.threads)?;
        let (tx, rx) = mpsc::sync_channel(config.queue_capacity);
        let depth = Arc::new(AtomicUsize::new(0));
        let ready = Arc::new(AtomicBool::new(false));
        let admission = Arc::new(Admission::new(config.max_queue_wait));
        let arrivals = Arc::new(ArrivalGaps::default());
        let motion_thread = if config.next_motion_thread {
            Some(MotionThread::start(policy.clone())?)
        } else {
            None
        };
        let motions_elsewhere = motion_thread.is_some();
        let mut worker = Worker {
            policy,
            rx,
            depth: depth.clone(),
            admission: admission.clone(),
            arrivals: arrivals.clone(),
            config: config.clone(),
            live: None,
            active: HashMap::new(),
            deferred: VecDeque::new(),
            motions: HashMap::new(),
            motion_thread,
            next_id: 0,
        };
        let ready_flag = ready.clone();
        std::thread::Builder::new()
            .name("rth-engine".into())
            .spawn(move || {
                pool.install(|| {
                    if let Err(e) = worker.warm_up() {
                        tracing::error!("model warm-up failed: {e}");
                        return;
                    }
                    ready_flag.store(true, Ordering::SeqCst);
                    tracing::info!("model warmed up; serving");
                    worker.run();
                })
            })?;
        Ok(Self {
            tx,
            depth,
            ready,
            admission,
            arrivals,
            motions_elsewhere,
        })
    }

    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::SeqCst)
    }

    /// Queues `job` unless the work ahead would keep it past its deadline or
    /// the queue-wait limit, or make a job in flight late, or the queue is
    /// full. A frame job counts as in flight until the returned guard drops.
    fn submit(&self, job: Job) -> Result<Option<Admitted>, ServeError> {
        let rows = job.rows(self.motions_elsewhere);
        let admitted = match &job {
            Job::Frame { job, .. } => Some(
                self.admission
                    .try_admit(rows, job.deadline, job.waited, Instant::now())
                    .map_err(overloaded)?,
            ),
            Job::Beam(_) => None,
        };
        self.arrivals.record(Instant::now());
        self.depth.fetch_add(1, Ordering::SeqCst);
        match self.tx.try_send(job) {
            Ok(()) => {
                metrics::gauge!(m::QUEUE_DEPTH).set(self.depth.load(Ordering::SeqCst) as f64);
                Ok(admitted)
            }
            Err(e) => {
                self.depth.fetch_sub(1, Ordering::SeqCst);
                self.admission.dequeued(rows);
                match e {
                    TrySendError::Full(_) => Err(overloaded(self.admission.drain_time())),
                    TrySendError::Disconnected(_) => Err(ServeError::Unavailable(
                        "the model thread has stopped".into(),
                    )),
                }
            }
        }
    }

    /// Refuses a step at once when the work already ahead of it would keep it
    /// past `budget` or the queue-wait limit: the check made before a frame
    /// costs a decode.
    pub fn check_room(&self, budget: Duration) -> Result<(), ServeError> {
        self.admission.check(budget).map_err(overloaded)
    }

    /// The latest a step that arrived at `arrived` may still be waiting,
    /// behind its own session's earlier steps or for its previous motion.
    pub fn wait_limit(&self, arrived: Instant) -> Instant {
        arrived + self.admission.max_wait()
    }

    /// The refusal of a step that waited past [`Engine::wait_limit`].
    pub fn waited_too_long(&self) -> ServeError {
        overloaded(self.admission.drain_time())
    }

    /// Runs a frame's queries; fails fast with `Overloaded` when it would wait
    /// too long or the queue is full.
    pub async fn run(&self, job: FrameJob) -> Result<FrameResult, ServeError> {
        let (reply, rx) = oneshot::channel();
        let _in_flight = self.submit(Job::Frame {
            job,
            enqueued: Instant::now(),
            reply,
        })?;
        rx.await.unwrap_or_else(|_| Err(dropped_job()))
    }

    /// Top-k motions by beam search, run on the model thread between decode steps.
    pub async fn top_motions(
        &self,
        pixels: Tensor,
        state: Vec<f32>,
        task: String,
        beam_width: usize,
        top_k: usize,
    ) -> Result<Vec<RankedMotion>, ServeError> {
        let (reply, rx) = oneshot::channel();
        self.submit(Job::Beam(BeamJob {
            pixels,
            state,
            task,
            beam_width,
            top_k,
            reply,
        }))?;
        rx.await.unwrap_or_else(|_| Err(dropped_job()))
    }
}

/// A next-step motion that waits to join the decode batch.
struct DeferredMotion {
    image: Arc<ImageState>,
    motion: NextMotion,
    since: Instant,
}

/// A next-step motion in the decode batch.
struct LiveMotion {
    reply: oneshot::Sender<Result<Vec<u32>, ServeError>>,
    since: Instant,
}

struct ActiveJob {
    reply: oneshot::Sender<Result<FrameResult, ServeError>>,
    image: Arc<ImageState>,
    kinds: Vec<QueryKind>,
    tokens: Vec<Option<Vec<u32>>>,
    batch_sizes: Vec<u32>,
    follow_up: Option<FollowUp>,
    rounds: u32,
    queue_wait: Duration,
    admitted: Instant,
}

/// A live query: which job it belongs to and which of its queries it is.
/// Next-step motions have jobs of their own (in `Worker::motions`).
#[derive(Clone, Copy)]
struct RowTag {
    job: u64,
    query: usize,
}

struct Worker {
    policy: Arc<Policy>,
    rx: mpsc::Receiver<Job>,
    depth: Arc<AtomicUsize>,
    admission: Arc<Admission>,
    arrivals: Arc<ArrivalGaps>,
    config: EngineConfig,
    live: Option<GreedyBatch<RowTag>>,
    active: HashMap<u64, ActiveJob>,
    deferred: VecDeque<DeferredMotion>,
    motions: HashMap<u64, LiveMotion>,
    motion_thread: Option<MotionThread>,
    next_id: u64,
}

/// Each motion query's prefill and, where its draft passed, its motion.
pub(crate) type CheckedMotions = (Vec<Arc<PrefilledQuery>>, Vec<Option<Vec<u32>>>);

/// Prefills next-step motion queries over their frames' image states, all
/// together, and checks their drafts.
pub(crate) fn prefill_next_motions(
    policy: &Policy,
    motions: &[(&Arc<ImageState>, &NextMotion)],
) -> rth_models::Result<CheckedMotions> {
    let items: Vec<PrefillItem> = motions
        .iter()
        .map(|(image, motion)| PrefillItem {
            image,
            prompt: &motion.prompt,
        })
        .collect();
    let prefilled: Vec<Arc<PrefilledQuery>> = policy
        .model
        .prefill(&items)?
        .into_iter()
        .map(Arc::new)
        .collect();
    let drafts: Vec<Option<&[u32]>> = motions.iter().map(|(_, m)| m.draft.as_deref()).collect();
    let verdicts = checked_drafts(policy, &prefilled, &drafts);
    Ok((prefilled, verdicts))
}

/// Checks the drafts of freshly prefilled motion queries, all in one
/// decoder pass: the accepted phrase per query, `None` where the query has no
/// draft, its draft failed, or the check itself failed (the query then
/// decodes token by token, as it would have without a draft).
pub(crate) fn checked_drafts(
    policy: &Policy,
    prefilled: &[Arc<PrefilledQuery>],
    drafts: &[Option<&[u32]>],
) -> Vec<Option<Vec<u32>>> {
    let mut verdicts = vec![None; drafts.len()];
    let with_draft: Vec<usize> = (0..drafts.len()).filter(|&i| drafts[i].is_some()).collect();
    if with_draft.is_empty() {
        return verdicts;
    }
    let checks: Vec<MotionDraft> = with_draft
        .iter()
        .map(|&i| MotionDraft {
            query: &prefilled[i],
            draft: drafts[i].expect("filtered above"),
        })
        .collect();
    match verify_motion_drafts(&policy.model, &policy.constraints, &checks) {
        Ok(checked) => {
            for (&i, verdict) in with_draft.iter().zip(checked) {
                verdicts[i] = verdict;
            }
        }
        Err(e) => tracing::error!("cannot check motion drafts: {e}"),
    }
    let accepted = verdicts.iter().flatten().count();
    metrics::counter!(m::MOTION_DRAFTS, "outcome" => "accepted").increment(accepted as u64);
    metrics::counter!(m::MOTION_DRAFTS, "outcome" => "rejected")
        .increment((with_draft.len() - accepted) as u64);
    verdicts
}

pub(crate) fn answer_next_motion(
    reply: oneshot::Sender<Result<Vec<u32>, ServeError>>,
    since: Instant,
    tokens: Vec<u32>,
) {
    metrics::histogram!(m::QUERY_DURATION, "query" => "next_motion")
        .record(since.elapsed().as_secs_f64());
    let _ = reply.send(Ok(tokens));
}

fn query_label(kind: QueryKind) -> &'static str {
    match kind {
        QueryKind::Motion => "motion",
        QueryKind::Action => "action",
    }
}

impl Worker {
    /// Takes `job` off the queue into `jobs`, counting its rows.
    fn take(&self, job: Job, jobs: &mut Vec<Job>, rows: &mut usize) {
        let d = self.depth.fetch_sub(1, Ordering::SeqCst) - 1;
        metrics::gauge!(m::QUEUE_DEPTH).set(d as f64);
        let job_rows = job.rows(self.motions_elsewhere());
        self.admission.taken(job_rows);
        *rows += job_rows;
        jobs.push(job);
    }

    /// Takes what is queued, without waiting, until `rows` reaches
    /// `--max-batch`; false once every sender is gone.
    fn take_queued(&self, jobs: &mut Vec<Job>, rows: &mut usize) -> bool {
        while *rows < self.config.max_batch {
            match self.rx.try_recv() {
                Ok(job) => self.take(job, jobs, rows),
                Err(TryRecvError::Empty) => return true,
                Err(TryRecvError::Disconnected) => return false,
            }
        }
        true
    }

    /// Whether next-step motions go to the next-motion thread, not this one.
    fn motions_elsewhere(&self) -> bool {
        self.motion_thread.is_some()
    }

    fn live_rows(&self) -> usize {
        self.live.as_ref().map_or(0, |l| l.len())
    }

    /// Live rows of jobs whose reply waits on them (not next-step motions).
    fn step_rows_live(&self) -> usize {
        self.live_rows() - self.motions.len()
    }

    /// Rows the model thread holds: decoding, or deferred until they decode.
    fn held_rows(&self) -> usize {
        self.live_rows() + self.deferred.len()
    }

    fn next_id(&mut self) -> u64 {
        self.next_id += 1;
        self.next_id
    }

    /// One async step on a gray frame, so the first request pays no warm-up.
    fn warm_up(&mut self) -> rth_models::Result<()> {
        let s = self.policy.config.image_size;
        let pixels = Tensor::zeros(
            (3, s, s),
            candle_core::DType::F32,
            self.policy.model.device(),
        )?;
        let images = self
            .policy
            .encode_pixels(&[pixels], &self.policy.zero_states(1))?;
        let input = rth_models::StepInput {
            image: &images[0],
            task: "warm up",
            previous_motion: Some("stop"),
        };
        self.policy.step(&[input], rth_models::StepMode::Async)?;
        Ok(())
    }

    fn run(&mut self) {
        // Model time spent since a query last finished.
        let mut busy = Duration::ZERO;
        loop {
            let Some(jobs) = self.gather() else {
                return;
            };
            let started = Instant::now();
            let outcome = catch_unwind(AssertUnwindSafe(|| {
                let admitted = self.admit(jobs);
                let released = self.release_deferred();
                admitted + released + self.decode_once()
            }));
            busy += started.elapsed();
            if let Ok(&finished) = outcome.as_ref() {
                if finished > 0 {
                    self.admission.record(finished, busy);
                    busy = Duration::ZERO;
                }
            }
            if outcome.is_err() {
                tracing::error!("the model panicked; failing the jobs in flight");
                self.fail_all("the model failed on this batch");
            }
            self.admission.set_live(self.held_rows());
        }
    }

    /// Fails every job and next motion the model thread holds.
    fn fail_all(&mut self, why: &str) {
        self.live = None;
        for (_, job) in self.active.drain() {
            let _ = job.reply.send(Err(ServeError::Internal(why.to_string())));
        }
        for (_, motion) in self.motions.drain() {
            let _ = motion
                .reply
                .send(Err(ServeError::Internal(why.to_string())));
        }
        for d in self.deferred.drain(..) {
            let _ = d
                .motion
                .reply
                .send(Err(ServeError::Internal(why.to_string())));
        }
    }

    /// The next jobs to admit: when idle, block for one, take whatever else is
    /// queued and wait up to `max_wait` for more if arrivals are that close
    /// together; while step rows decode, none; while only next-step motions
    /// decode or wait, whatever is queued. Always up to capacity. `None` once
    /// every sender is gone and nothing is left.
    fn gather(&mut self) -> Option<Vec<Job>> {
        let mut jobs = Vec::new();
        let max = self.config.max_batch;
        if self.held_rows() == 0 {
            let first = self.rx.recv().ok()?;
            let mut rows = 0;
            self.take(first, &mut jobs, &mut rows);
            let wait = if self.arrivals.worth_waiting(self.config.max_wait) {
                self.config.max_wait
            } else {
                Duration::ZERO
            };
            let until = Instant::now() + wait;
            let reason = loop {
                // Whatever is queued already joins, waiting or not.
                if !self.take_queued(&mut jobs, &mut rows) {
                    break "idle";
                }
                if rows >= max {
                    break "full";
                }
                let now = Instant::now();
                if now >= until {
                    break if wait.is_zero() {
                        "idle"
                    } else {
                        "wait_expired"
                    };
                }
                match self.rx.recv_timeout(until - now) {
                    Ok(job) => self.take(job, &mut jobs, &mut rows),
                    Err(RecvTimeoutError::Timeout) => break "wait_expired",
                    Err(RecvTimeoutError::Disconnected) => break "idle",
                }
            };
            metrics::counter!(m::BATCH_DECISIONS, "reason" => reason).increment(1);
        } else if self.step_rows_live() > 0 {
            // Step rows first: a new frame's encoding would stall every live
            // row for as long as a dozen decode steps, so new jobs wait until
            // the step rows have finished (next-step motions do not hold them).
        } else {
            let mut rows = self.live_rows();
            self.take_queued(&mut jobs, &mut rows);
            if !jobs.is_empty() {
                metrics::counter!(m::BATCH_DECISIONS, "reason" => "joined").increment(1);
            }
        }
        Some(jobs)
    }

    /// Encodes and joins new frame jobs; the number of queries their drafts
    /// finished at once.
    fn admit(&mut self, jobs: Vec<Job>) -> usize {
        let now = Instant::now();
        let mut frames = Vec::new();
        for job in jobs {
            match job {
                Job::Beam(beam) => self.run_beam(beam),
                Job::Frame {
                    job,
                    enqueued,
                    reply,
                } => {
                    if job.deadline <= now {
                        metrics::counter!(m::DROPPED_EXPIRED).increment(1);
                        let _ = reply.send(Err(ServeError::DeadlineExceeded));
                        continue;
                    }
                    if reply.is_closed() {
                        metrics::counter!(m::DROPPED_CANCELLED).increment(1);
                        continue;
                    }
                    let wait = now - enqueued;
                    metrics::histogram!(m::QUEUE_WAIT).record(wait.as_secs_f64());
                    frames.push((job, reply, wait));
                }
            }
        }
        if frames.is_empty() {
            return 0;
        }
        let pixels: Vec<Tensor> = frames.iter().map(|(j, _, _)| j.pixels.clone()).collect();
        let states: Vec<Vec<f32>> = frames.iter().map(|(j, _, _)| j.state.clone()).collect();
        let admitted = Instant::now();
        let images = match self.policy.encode_pixels(&pixels, &states) {
            Ok(images) => images,
            Err(e) => {
                for (_, reply, _) in frames {
                    let _ = reply.send(Err(ServeError::Internal(e.to_string())));
                }
                return 0;
            }
        };
        let mut new = Vec::with_capacity(frames.len());
        for ((job, reply, wait), image) in frames.into_iter().zip(images) {
            let id = self.next_id();
            if let Some(motion) = job.next_motion {
                let motion = match &self.motion_thread {
                    Some(thread) => thread.submit(image.clone(), motion).err(),
                    None => Some(motion),
                };
                if let Some(motion) = motion {
                    self.deferred.push_back(DeferredMotion {
                        image: image.clone(),
                        motion,
                        since: admitted,
                    });
                }
            }
            self.active.insert(
                id,
                ActiveJob {
                    reply,
                    image,
                    kinds: vec![],
                    tokens: vec![],
                    batch_sizes: vec![],
                    follow_up: job.follow_up,
                    rounds: 1,
                    queue_wait: wait,
                    admitted,
                },
            );
            new.push((id, job.queries));
        }
        self.join_queries(new)
    }

    /// Prefills queries of active jobs over their frames' image states, all
    /// together; a motion query whose draft passes is done at once, the rest
    /// join the live decode batch. Returns the number of queries done at once.
    fn join_queries(&mut self, new: Vec<(u64, Vec<QuerySpec>)>) -> usize {
        let prefilled = {
            let items: Vec<PrefillItem> = new
                .iter()
                .flat_map(|(id, queries)| {
                    let image = &self.active[id].image;
                    queries.iter().map(move |q| PrefillItem {
                        image,
                        prompt: &q.prompt,
                    })
                })
                .collect();
            self.policy.model.prefill(&items)
        };
        let prefilled: Vec<Arc<PrefilledQuery>> = match prefilled {
            Ok(p) => p.into_iter().map(Arc::new).collect(),
            Err(e) => {
                for (id, _) in new {
                    if let Some(job) = self.active.remove(&id) {
                        let _ = job.reply.send(Err(ServeError::Internal(e.to_string())));
                    }
                }
                return 0;
            }
        };
        let verdicts = {
            let drafts: Vec<Option<&[u32]>> = new
                .iter()
                .flat_map(|(_, queries)| queries.iter().map(|q| q.draft.as_deref()))
                .collect();
            checked_drafts(&self.policy, &prefilled, &drafts)
        };
        let drafted = verdicts.iter().flatten().count() as u32;
        let live = self
            .live
            .get_or_insert_with(|| GreedyBatch::new(&self.policy.model, false));
        let mut done_at_once = Vec::new();
        let mut rows = prefilled.into_iter().zip(verdicts);
        for (id, queries) in new {
            let job = self.active.get_mut(&id).expect("active until answered");
            for q in queries {
                let query = job.tokens.len();
                job.tokens.push(None);
                job.kinds.push(q.kind);
                let (p, verdict) = rows.next().expect("one prefilled query per spec");
                let tag = RowTag { job: id, query };
                match verdict {
                    Some(tokens) => {
                        job.batch_sizes.push(drafted);
                        done_at_once.push((tag, tokens));
                    }
                    None => {
                        job.batch_sizes.push(0);
                        if let Err(e) = live.join(tag, q.kind, p) {
                            tracing::error!("cannot join the decode batch: {e}");
                        }
                    }
                }
            }
        }
        let mut finished = done_at_once.len();
        let mut follow_ups = Vec::new();
        for (tag, tokens) in done_at_once {
            self.query_done(tag, tokens, &mut follow_ups);
        }
        if !follow_ups.is_empty() {
            finished += self.join_queries(follow_ups);
        }
        finished
    }

    /// Prefills the deferred next-step motions that are due (see
    /// [`batching::release`]), answers those whose draft passes and joins the
    /// rest to the live batch; drops those nobody awaits. Returns the number
    /// answered at once.
    fn release_deferred(&mut self) -> usize {
        let before = self.deferred.len();
        self.deferred.retain(|d| !d.motion.reply.is_closed());
        if self.deferred.len() < before {
            metrics::counter!(m::DROPPED_CANCELLED)
                .increment((before - self.deferred.len()) as u64);
        }
        if self.deferred.is_empty() {
            return 0;
        }
        let now = Instant::now();
        let view: Vec<batching::Deferred> = self
            .deferred
            .iter()
            .map(|d| batching::Deferred {
                wanted: d.motion.wanted.load(Ordering::SeqCst),
                waited: now - d.since,
            })
            .collect();
        let live_rows = self.live_rows();
        let chosen = batching::release(
            &view,
            self.step_rows_live(),
            self.config.max_batch.saturating_sub(live_rows),
            self.config.motion_defer,
        );
        if chosen.is_empty() {
            return 0;
        }
        let mut taken: Vec<DeferredMotion> = chosen
            .iter()
            .rev()
            .filter_map(|&i| self.deferred.remove(i))
            .collect();
        taken.reverse();
        let motions: Vec<(&Arc<ImageState>, &NextMotion)> =
            taken.iter().map(|d| (&d.image, &d.motion)).collect();
        let (prefilled, verdicts) = match prefill_next_motions(&self.policy, &motions) {
            Ok(done) => done,
            Err(e) => {
                for d in taken {
                    let _ = d
                        .motion
                        .reply
                        .send(Err(ServeError::Internal(e.to_string())));
                }
                return 0;
            }
        };
        let mut answered = 0;
        for ((d, p), verdict) in taken.into_iter().zip(prefilled).zip(verdicts) {
            if let Some(tokens) = verdict {
                answered += 1;
                answer_next_motion(d.motion.reply, d.since, tokens);
                continue;
            }
            let id = self.next_id();
            let live = self
                .live
                .get_or_insert_with(|| GreedyBatch::new(&self.policy.model, false));
            if let Err(e) = live.join(RowTag { job: id, query: 0 }, QueryKind::Motion, p) {
                tracing::error!("cannot join the decode batch: {e}");
                continue;
            }
            self.motions.insert(
                id,
                LiveMotion {
                    reply: d.motion.reply,
                    since: d.since,
                },
            );
        }
        answered
    }

    /// Drops the live rows of jobs and next motions whose caller has gone.
    fn drop_cancelled(&mut self) {
        let gone: Vec<u64> = self
            .active
            .iter()
            .filter(|(_, job)| job.reply.is_closed())
            .map(|(id, _)| *id)
            .chain(
                self.motions
                    .iter()
                    .filter(|(_, motion)| motion.reply.is_closed())
                    .map(|(id, _)| *id),
            )
            .collect();
        if gone.is_empty() {
            return;
        }
        for id in &gone {
            self.active.remove(id);
            self.motions.remove(id);
        }
        metrics::counter!(m::DROPPED_CANCELLED).increment(gone.len() as u64);
        if let Some(live) = self.live.as_mut() {
            if let Err(e) = live.retain(|tag| !gone.contains(&tag.job)) {
                tracing::error!("cannot drop cancelled queries: {e}");
            }
        }
    }

    /// One decode step of the live batch; the number of queries it finished.
    fn decode_once(&mut self) -> usize {
        self.drop_cancelled();
        let Some(live) = self.live.as_mut() else {
            return 0;
        };
        if live.is_empty() {
            return 0;
        }
        let rows = live.len();
        metrics::histogram!(m::BATCH_SIZE).record(rows as f64);
        metrics::counter!(m::DECODED_TOKENS).increment(rows as u64);
        for job in self.active.values_mut() {
            for (i, size) in job.batch_sizes.iter_mut().enumerate() {
                if job.tokens[i].is_none() {
                    *size = (*size).max(rows as u32);
                }
            }
        }
        let finished = match live.step(&self.policy.model, &self.policy.constraints) {
            Ok(f) => f,
            Err(e) => {
                tracing::error!("decode step failed: {e}");
                self.fail_all(&e.to_string());
                return 0;
            }
        };
        // Before any reply: a caller that steps again at once sees the rows gone.
        self.admission.set_live(self.held_rows());
        let mut count = finished.len();
        let mut follow_ups = Vec::new();
        for f in finished {
            match self.motions.remove(&f.tag.job) {
                Some(motion) => answer_next_motion(motion.reply, motion.since, f.tokens),
                None => self.query_done(f.tag, f.tokens, &mut follow_ups),
            }
        }
        if !follow_ups.is_empty() {
            count += self.join_queries(follow_ups);
        }
        count
    }

    /// Records a finished query of an active job. Once all of the job's
    /// queries are done, queues its follow-up queries or answers it.
    fn query_done(
        &mut self,
        tag: RowTag,
        tokens: Vec<u32>,
        follow_ups: &mut Vec<(u64, Vec<QuerySpec>)>,
    ) {
        let Some(job) = self.active.get_mut(&tag.job) else {
            return;
        };
        job.tokens[tag.query] = Some(tokens);
        if !job.tokens.iter().all(Option::is_some) {
            return;
        }
        if let Some(follow_up) = job.follow_up.take() {
            let tokens: Vec<Vec<u32>> = job.tokens.iter().flatten().cloned().collect();
            match follow_up(&tokens) {
                Ok(queries) => {
                    job.rounds += 1;
                    follow_ups.push((tag.job, queries));
                }
                Err(e) => {
                    let job = self.active.remove(&tag.job).expect("present above");
                    let _ = job.reply.send(Err(e));
                }
            }
            return;
        }
        let job = self.active.remove(&tag.job).expect("present above");
        let model_time = job.admitted.elapsed();
        for &kind in &job.kinds {
            metrics::histogram!(m::QUERY_DURATION, "query" => query_label(kind))
                .record(model_time.as_secs_f64());
        }
        let _ = job.reply.send(Ok(FrameResult {
            tokens: job.tokens.into_iter().flatten().collect(),
            queue_wait: job.queue_wait,
            model_time,
            batch_sizes: job.batch_sizes,
            rounds: job.rounds,
        }));
    }

    fn run_beam(&mut self, beam: BeamJob) {
        let result = self
            .policy
            .encode_pixels(&[beam.pixels], &[beam.state])
            .and_then(|images| {
                self.policy
                    .top_motions(&images[0], &beam.task, beam.beam_width, beam.top_k)
            });
        let _ = beam
            .reply
            .send(result.map_err(|e| ServeError::from_model("task", e)));
    }
}
