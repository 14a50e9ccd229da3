//! The model thread ("engine"): owns the batching loop. Request handlers send
//! [`FrameJob`]s over a bounded queue and await a oneshot reply; the loop
//!
//! 1. waits for work (when idle, up to `max_wait` for a batch to form),
//! 2. drops jobs whose deadline passed or whose caller has gone, counted,
//!    before they cost a round (and a gone caller's queries between decode steps),
//! 3. encodes each new frame once (the shared image state of its queries),
//! 4. prefills all new queries together and joins them to the live decode batch,
//! 5. runs one decode step for every live query, replying to finished jobs,
//!
//! and pulls newly queued jobs in between decode steps (continuous batching).
//! Every batch formation is counted with its reason.

use std::collections::HashMap;
use std::panic::{catch_unwind, AssertUnwindSafe};
use std::sync::atomic::{AtomicBool, AtomicUsize, Ordering};
use std::sync::mpsc::{self, RecvTimeoutError, TrySendError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use candle_core::Tensor;
use rth_models::decoding::{GreedyBatch, QueryKind};
use rth_models::policy::RankedMotion;
use rth_models::threads::model_thread_pool;
use rth_models::{Policy, PrefillItem};
use tokio::sync::oneshot;

use crate::admission::Admission;
use crate::error::ServeError;
use crate::metrics as m;

#[derive(Debug, Clone)]
pub struct EngineConfig {
    /// Most live queries in one decode batch.
    pub max_batch: usize,
    /// How long an idle engine waits for more work to form a batch.
    pub max_wait: Duration,
    /// Frame jobs that may wait in the queue.
    pub queue_capacity: usize,
    /// A frame job expected to wait longer than this for the model is refused.
    pub max_queue_wait: Duration,
    pub threads: usize,
}

/// One query of a frame job.
pub struct QuerySpec {
    pub kind: QueryKind,
    pub prompt: Vec<u32>,
}

/// A frame and the queries to run over it, sharing one image encoding.
pub struct FrameJob {
    pub pixels: Tensor,
    pub queries: Vec<QuerySpec>,
    pub deadline: Instant,
}

/// Results of a frame job, one token list per query, in order.
#[derive(Debug, Clone)]
pub struct FrameResult {
    pub tokens: Vec<Vec<u32>>,
    pub queue_wait: Duration,
    pub model_time: Duration,
    /// Largest decode batch each query ran in.
    pub batch_sizes: Vec<u32>,
}

struct BeamJob {
    pixels: Tensor,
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
    fn rows(&self) -> usize {
        match self {
            Job::Frame { job, .. } => job.queries.len(),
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
}

fn overloaded(retry_after: Duration) -> ServeError {
    metrics::counter!(m::REJECTED_OVERLOAD).increment(1);
    ServeError::Overloaded {
        retry_after_ms: (retry_after.as_millis() as u64).max(1),
    }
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
        let mut worker = Worker {
            policy,
            rx,
            depth: depth.clone(),
            admission: admission.clone(),
            config: config.clone(),
            live: None,
            active: HashMap::new(),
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
        })
    }

    pub fn is_ready(&self) -> bool {
        self.ready.load(Ordering::SeqCst)
    }

    /// Queues `job` unless the work ahead would keep it past its deadline or
    /// the queue-wait limit, or the queue is full.
    fn submit(&self, job: Job) -> Result<(), ServeError> {
        let rows = job.rows();
        if let Job::Frame { job, .. } = &job {
            self.admission
                .try_admit(rows, job.deadline, Instant::now())
                .map_err(overloaded)?;
        }
        self.depth.fetch_add(1, Ordering::SeqCst);
        match self.tx.try_send(job) {
            Ok(()) => {
                metrics::gauge!(m::QUEUE_DEPTH).set(self.depth.load(Ordering::SeqCst) as f64);
                Ok(())
            }
            Err(e) => {
                self.depth.fetch_sub(1, Ordering::SeqCst);
                self.admission.withdraw(rows);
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

    /// Runs a frame's queries; fails fast with `Overloaded` when it would wait
    /// too long or the queue is full.
    pub async fn run(&self, job: FrameJob) -> Result<FrameResult, ServeError> {
        let (reply, rx) = oneshot::channel();
        self.submit(Job::Frame {
            job,
            enqueued: Instant::now(),
            reply,
        })?;
        rx.await.unwrap_or_else(|_| {
            Err(ServeError::Internal(
                "the model thread dropped a job".into(),
            ))
        })
    }

    /// Top-k motions by beam search, run on the model thread between decode steps.
    pub async fn top_motions(
        &self,
        pixels: Tensor,
        task: String,
        beam_width: usize,
        top_k: usize,
    ) -> Result<Vec<RankedMotion>, ServeError> {
        let (reply, rx) = oneshot::channel();
        self.submit(Job::Beam(BeamJob {
            pixels,
            task,
            beam_width,
            top_k,
            reply,
        }))?;
        rx.await.unwrap_or_else(|_| {
            Err(ServeError::Internal(
                "the model thread dropped a job".into(),
            ))
        })
    }
}

struct ActiveJob {
    reply: oneshot::Sender<Result<FrameResult, ServeError>>,
    tokens: Vec<Option<Vec<u32>>>,
    kinds: Vec<QueryKind>,
    batch_sizes: Vec<u32>,
    queue_wait: Duration,
    admitted: Instant,
}

/// A live query: which job it belongs to and which of its queries it is.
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
    config: EngineConfig,
    live: Option<GreedyBatch<RowTag>>,
    active: HashMap<u64, ActiveJob>,
    next_id: u64,
}

impl Worker {
    fn received(&self, job: &Job) {
        let d = self.depth.fetch_sub(1, Ordering::SeqCst) - 1;
        metrics::gauge!(m::QUEUE_DEPTH).set(d as f64);
        self.admission.taken(job.rows());
    }

    fn live_rows(&self) -> usize {
        self.live.as_ref().map_or(0, |l| l.len())
    }

    /// One async step on a gray frame, so the first request pays no warm-up.
    fn warm_up(&mut self) -> rth_models::Result<()> {
        let s = self.policy.config.architecture.image_size;
        let pixels = Tensor::zeros(
            (3, s, s),
            candle_core::DType::F32,
            self.policy.model.device(),
        )?;
        let images = self.policy.encode_pixels(&[pixels])?;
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
                self.admit(jobs);
                self.decode_once()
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
                self.live = None;
                for (_, job) in self.active.drain() {
                    let _ = job.reply.send(Err(ServeError::Internal(
                        "the model failed on this batch".into(),
                    )));
                }
            }
            self.admission.set_live(self.live_rows());
        }
    }

    /// The next jobs to admit: when idle, block for one and wait up to
    /// `max_wait` for more; when decoding, take whatever is queued, up to capacity.
    /// `None` once every sender is gone and nothing is left.
    fn gather(&mut self) -> Option<Vec<Job>> {
        let mut jobs = Vec::new();
        let max = self.config.max_batch;
        if self.live_rows() == 0 {
            let first = self.rx.recv().ok()?;
            self.received(&first);
            let mut rows = first.rows();
            jobs.push(first);
            let until = Instant::now() + self.config.max_wait;
            let reason = loop {
                if rows >= max {
                    break "full";
                }
                let now = Instant::now();
                if now >= until {
                    break if self.config.max_wait.is_zero() {
                        "idle"
                    } else {
                        "wait_expired"
                    };
                }
                match self.rx.recv_timeout(until - now) {
                    Ok(job) => {
                        self.received(&job);
                        rows += job.rows();
                        jobs.push(job);
                    }
                    Err(RecvTimeoutError::Timeout) => break "wait_expired",
                    Err(RecvTimeoutError::Disconnected) => break "idle",
                }
            };
            metrics::counter!(m::BATCH_DECISIONS, "reason" => reason).increment(1);
        } else {
            let mut rows = self.live_rows();
            while rows < max {
                match self.rx.try_recv() {
                    Ok(job) => {
                        self.received(&job);
                        rows += job.rows();
                        jobs.push(job);
                    }
                    Err(_) => break,
                }
            }
            if !jobs.is_empty() {
                metrics::counter!(m::BATCH_DECISIONS, "reason" => "joined").increment(1);
            }
        }
        Some(jobs)
    }

    fn admit(&mut self, jobs: Vec<Job>) {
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
            return;
        }
        let pixels: Vec<Tensor> = frames.iter().map(|(j, _, _)| j.pixels.clone()).collect();
        let admitted = Instant::now();
        let prefilled = self.policy.encode_pixels(&pixels).and_then(|images| {
            let items: Vec<PrefillItem> = frames
                .iter()
                .zip(&images)
                .flat_map(|((job, _, _), image)| {
                    job.queries.iter().map(move |q| PrefillItem {
                        image,
                        prompt: &q.prompt,
                    })
                })
                .collect();
            self.policy.model.prefill(&items)
        });
        let prefilled = match prefilled {
            Ok(p) => p,
            Err(e) => {
                for (_, reply, _) in frames {
                    let _ = reply.send(Err(ServeError::Internal(e.to_string())));
                }
                return;
            }
        };
        let live = self
            .live
            .get_or_insert_with(|| GreedyBatch::new(&self.policy.model, false));
        let mut prefilled = prefilled.into_iter();
        for (job, reply, wait) in frames {
            let id = self.next_id;
            self.next_id += 1;
            let kinds: Vec<QueryKind> = job.queries.iter().map(|q| q.kind).collect();
            for (query, &kind) in kinds.iter().enumerate() {
                let q = prefilled.next().expect("one prefilled query per spec");
                if let Err(e) = live.join(RowTag { job: id, query }, kind, Arc::new(q)) {
                    tracing::error!("cannot join the decode batch: {e}");
                }
            }
            self.active.insert(
                id,
                ActiveJob {
                    reply,
                    tokens: vec![None; kinds.len()],
                    batch_sizes: vec![0; kinds.len()],
                    kinds,
                    queue_wait: wait,
                    admitted,
                },
            );
        }
    }

    /// One decode step of the live batch; the number of queries it finished.
    fn decode_once(&mut self) -> usize {
        let Some(live) = self.live.as_mut() else {
            return 0;
        };
        let gone: Vec<u64> = self
            .active
            .iter()
            .filter(|(_, job)| job.reply.is_closed())
            .map(|(id, _)| *id)
            .collect();
        if !gone.is_empty() {
            for id in &gone {
                self.active.remove(id);
            }
            metrics::counter!(m::DROPPED_CANCELLED).increment(gone.len() as u64);
            if let Err(e) = live.retain(|tag| !gone.contains(&tag.job)) {
                tracing::error!("cannot drop cancelled queries: {e}");
            }
        }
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
                self.live = None;
                for (_, job) in self.active.drain() {
                    let _ = job.reply.send(Err(ServeError::Internal(e.to_string())));
                }
                return 0;
            }
        };
        let count = finished.len();
        // Before any reply: a caller that steps again at once sees the rows gone.
        self.admission.set_live(live.len());
        for f in finished {
            let Some(job) = self.active.get_mut(&f.tag.job) else {
                continue;
            };
            job.tokens[f.tag.query] = Some(f.tokens);
            if job.tokens.iter().all(Option::is_some) {
                let job = self.active.remove(&f.tag.job).expect("present above");
                let model_time = job.admitted.elapsed();
                for kind in &job.kinds {
                    let label = match kind {
                        QueryKind::Motion => "motion",
                        QueryKind::Action => "action",
                    };
                    metrics::histogram!(m::QUERY_DURATION, "query" => label)
                        .record(model_time.as_secs_f64());
                }
                let _ = job.reply.send(Ok(FrameResult {
                    tokens: job
                        .tokens
                        .into_iter()
                        .map(|t| t.expect("all some"))
                        .collect(),
                    queue_wait: job.queue_wait,
                    model_time,
                    batch_sizes: job.batch_sizes,
                }));
            }
        }
        count
    }

    fn run_beam(&mut self, beam: BeamJob) {
        let result = self
            .policy
            .encode_pixels(&[beam.pixels])
            .and_then(|images| {
                self.policy
                    .top_motions(&images[0], &beam.task, beam.beam_width, beam.top_k)
            });
        let _ = beam
            .reply
            .send(result.map_err(|e| ServeError::from_model("task", e)));
    }
}
