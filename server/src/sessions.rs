//! Sessions: one per robot, created on its first step, expired after an idle
//! time. A session keeps its step index, the motion predicted for its next
//! step, its operator correction, and a broadcast of its steps for watchers.
//! Steps of one session run one at a time; a step that arrives while the
//! previous one is still running waits for it, and an async step whose
//! previous step's next motion is still decoding (see `PendingMotion`) waits
//! for that motion.

use std::collections::HashMap;
use std::sync::atomic::{AtomicBool, Ordering};
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use serde::Serialize;
use tokio::sync::{broadcast, watch};

use crate::error::ServeError;

/// An operator's motion override.
#[derive(Debug, Clone)]
pub struct Correction {
    pub motion: String,
    pub steps_left: Option<u32>,
    pub expires_at: Option<Instant>,
}

impl Correction {
    pub fn is_expired(&self, now: Instant) -> bool {
        self.steps_left == Some(0) || self.expires_at.is_some_and(|t| now >= t)
    }
}

/// What a client or console sees of a correction.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct CorrectionView {
    pub session_id: String,
    pub active: bool,
    pub motion: String,
    pub steps_left: u32,
    pub seconds_left: f64,
}

#[derive(Debug, Clone, Default)]
pub struct SessionState {
    pub episode_id: String,
    pub task: String,
    pub step_index: u64,
    pub next_motion: Option<String>,
    /// Last motion a motion query produced (fixed-frequency mode reuses it).
    pub last_predicted: Option<String>,
    pub correction: Option<Correction>,
    /// The next-step motion of the last async step, while it is still being
    /// decoded (the step was answered as soon as its action was).
    pub pending_motion: Option<PendingMotion>,
}

/// A next-step motion being decoded; `None` once done means it failed.
pub type MotionOutcome = Option<Option<String>>;

/// A handle on a next-step motion still being decoded.
#[derive(Debug, Clone)]
pub struct PendingMotion {
    /// Tells the model thread that the session's next step waits for it.
    pub wanted: Arc<AtomicBool>,
    pub done: watch::Receiver<MotionOutcome>,
}

impl PendingMotion {
    /// A pending motion and the sender that completes it.
    pub fn new() -> (Self, watch::Sender<MotionOutcome>) {
        let (tx, done) = watch::channel(None);
        let pending = Self {
            wanted: Arc::new(AtomicBool::new(false)),
            done,
        };
        (pending, tx)
    }

    pub fn is(&self, other: &PendingMotion) -> bool {
        Arc::ptr_eq(&self.wanted, &other.wanted)
    }

    /// Waits for the motion, asking the model thread to decode it now; `None`
    /// when it failed.
    pub async fn wait(mut self) -> Option<String> {
        self.wanted.store(true, Ordering::SeqCst);
        match self.done.wait_for(Option::is_some).await {
            Ok(outcome) => outcome.clone().flatten(),
            Err(_) => None,
        }
    }
}

impl SessionState {
    /// The active correction, dropping it first if it has expired.
    pub fn active_correction(&mut self, now: Instant) -> Option<String> {
        if self.correction.as_ref().is_some_and(|c| c.is_expired(now)) {
            self.correction = None;
        }
        self.correction.as_ref().map(|c| c.motion.clone())
    }
}

/// One named action value, in the action space's order.
#[derive(Debug, Clone, Serialize, PartialEq)]
pub struct NamedValue {
    pub name: String,
    pub value: f32,
}

/// One step as watchers see it.
#[derive(Debug, Clone, Serialize)]
pub struct SessionEvent {
    pub session_id: String,
    pub episode_id: String,
    pub step_index: u64,
    pub task: String,
    pub predicted_motion: String,
    pub motion_used: String,
    pub action: Vec<NamedValue>,
    pub correction_active: bool,
    pub correction: String,
    pub server_time_unix_us: u64,
    pub snapshot: bool,
}

pub struct Session {
    pub id: String,
    /// Held for the whole of a step, so a session's steps run in order.
    pub step_lock: tokio::sync::Mutex<()>,
    /// Never held across an await.
    pub state: Mutex<SessionState>,
    /// Made by the first watcher: 256 event slots are most of a session's
    /// memory, and most sessions are never watched.
    events: Mutex<Option<broadcast::Sender<SessionEvent>>>,
    last_seen: Mutex<Instant>,
}

impl Session {
    pub fn touch(&self) {
        *self.last_seen.lock().expect("not poisoned") = Instant::now();
    }

    /// Tells the session's watchers, if it has any, about a step.
    pub fn publish(&self, event: SessionEvent) {
        if let Some(events) = self.events.lock().expect("not poisoned").as_ref() {
            let _ = events.send(event);
        }
    }

    fn watchers(&self) -> usize {
        self.events
            .lock()
            .expect("not poisoned")
            .as_ref()
            .map_or(0, broadcast::Sender::receiver_count)
    }

    /// The session's state as the first event a watcher gets.
    pub fn snapshot_event(&self, now: Instant, server_time_unix_us: u64) -> SessionEvent {
        let mut state = self.state.lock().expect("not poisoned");
        let correction = state.active_correction(now).unwrap_or_default();
        SessionEvent {
            session_id: self.id.clone(),
            episode_id: state.episode_id.clone(),
            step_index: state.step_index,
            task: state.task.clone(),
            predicted_motion: state.next_motion.clone().unwrap_or_default(),
            motion_used: String::new(),
            action: vec![],
            correction_active: !correction.is_empty(),
            correction,
            server_time_unix_us,
            snapshot: true,
        }
    }

    /// The snapshot, then every step as it happens.
    pub fn watch(&self) -> impl tokio_stream::Stream<Item = SessionEvent> + Send + 'static {
        use tokio_stream::StreamExt;
        let receiver = self
            .events
            .lock()
            .expect("not poisoned")
            .get_or_insert_with(|| broadcast::channel(256).0)
            .subscribe();
        let updates = tokio_stream::wrappers::BroadcastStream::new(receiver).filter_map(|e| e.ok());
        let first = self.snapshot_event(Instant::now(), crate::step::unix_us());
        tokio_stream::once(first).chain(updates)
    }

    pub fn correction_view(&self, now: Instant) -> CorrectionView {
        let mut state = self.state.lock().expect("not poisoned");
        state.active_correction(now);
        correction_view(&self.id, state.correction.as_ref(), now)
    }
}

pub fn correction_view(session_id: &str, c: Option<&Correction>, now: Instant) -> CorrectionView {
    CorrectionView {
        session_id: session_id.to_string(),
        active: c.is_some(),
        motion: c.map(|c| c.motion.clone()).unwrap_or_default(),
        steps_left: c.and_then(|c| c.steps_left).unwrap_or(0),
        seconds_left: c
            .and_then(|c| c.expires_at)
            .map_or(0.0, |t| t.saturating_duration_since(now).as_secs_f64()),
    }
}

pub struct SessionStore {
    sessions: Mutex<HashMap<String, Arc<Session>>>,
    idle_timeout: Duration,
    max_sessions: usize,
}

impl SessionStore {
    pub fn new(idle_timeout: Duration, max_sessions: usize) -> Self {
        Self {
            sessions: Mutex::new(HashMap::new()),
            idle_timeout,
            max_sessions,
        }
    }

    /// The session, made if it is new and there is room for it.
    pub fn get_or_create(&self, id: &str) -> Result<Arc<Session>, ServeError> {
        let mut sessions = self.sessions.lock().expect("not poisoned");
        if sessions.len() >= self.max_sessions && !sessions.contains_key(id) {
            return Err(ServeError::TooManySessions(self.max_sessions));
        }
        let session = sessions
            .entry(id.to_string())
            .or_insert_with(|| {
                Arc::new(Session {
                    id: id.to_string(),
                    step_lock: tokio::sync::Mutex::new(()),
                    state: Mutex::new(SessionState::default()),
                    events: Mutex::new(None),
                    last_seen: Mutex::new(Instant::now()),
                })
            })
            .clone();
        metrics::gauge!(crate::metrics::ACTIVE_SESSIONS).set(sessions.len() as f64);
        session.touch();
        Ok(session)
    }

    /// Drops the session if nothing ever happened in it and nobody holds or
    /// watches it: what a failed first step leaves.
    pub fn remove_if_unused(&self, id: &str) {
        let mut sessions = self.sessions.lock().expect("not poisoned");
        let unused = sessions.get(id).is_some_and(|s| {
            let state = s.state.lock().expect("not poisoned");
            Arc::strong_count(s) == 1
                && s.watchers() == 0
                && state.step_index == 0
                && state.next_motion.is_none()
                && state.correction.is_none()
        });
        if unused {
            sessions.remove(id);
            metrics::gauge!(crate::metrics::ACTIVE_SESSIONS).set(sessions.len() as f64);
        }
    }

    pub fn get(&self, id: &str) -> Option<Arc<Session>> {
        self.sessions.lock().expect("not poisoned").get(id).cloned()
    }

    pub fn len(&self) -> usize {
        self.sessions.lock().expect("not poisoned").len()
    }

    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Drops sessions idle longer than the timeout that nobody is stepping or
    /// watching; returns how many went.
    pub fn expire_idle(&self, now: Instant) -> usize {
        let mut sessions = self.sessions.lock().expect("not poisoned");
        let before = sessions.len();
        sessions.retain(|_, s| {
            let idle = now.saturating_duration_since(*s.last_seen.lock().expect("not poisoned"));
            idle < self.idle_timeout || Arc::strong_count(s) > 1 || s.watchers() > 0
        });
        metrics::gauge!(crate::metrics::ACTIVE_SESSIONS).set(sessions.len() as f64);
        before - sessions.len()
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn idle_sessions_expire_and_busy_ones_stay() {
        let store = SessionStore::new(Duration::from_secs(10), 100);
        let held = store.get_or_create("a").unwrap();
        store.get_or_create("b").unwrap();
        let later = Instant::now() + Duration::from_secs(11);
        assert_eq!(store.expire_idle(later), 1);
        assert!(store.get("a").is_some() && store.get("b").is_none());
        drop(held);
        assert_eq!(store.expire_idle(later), 1);
        assert!(store.is_empty());
    }

    #[test]
    fn sessions_are_capped_but_known_ones_are_still_served() {
        let store = SessionStore::new(Duration::from_secs(10), 2);
        store.get_or_create("a").unwrap();
        store.get_or_create("b").unwrap();
        let Err(err) = store.get_or_create("c") else {
            panic!("a third session was made")
        };
        assert_eq!(err.code_name(), "resource_exhausted");
        assert!(err.to_string().contains("--max-sessions"), "{err}");
        assert!(store.get_or_create("a").is_ok());
    }

    #[test]
    fn only_untouched_unheld_sessions_are_removed_as_unused() {
        let store = SessionStore::new(Duration::from_secs(10), 100);
        store.get_or_create("fresh").unwrap();
        store.remove_if_unused("fresh");
        assert!(store.get("fresh").is_none());
        let held = store.get_or_create("held").unwrap();
        store.remove_if_unused("held");
        assert!(store.get("held").is_some());
        drop(held);
        store
            .get_or_create("stepped")
            .unwrap()
            .state
            .lock()
            .unwrap()
            .step_index = 1;
        store.remove_if_unused("stepped");
        assert!(store.get("stepped").is_some());
        let watch = store.get_or_create("watched").unwrap().watch();
        store.remove_if_unused("watched");
        assert!(store.get("watched").is_some());
        drop(watch);
    }

    #[test]
    fn a_watched_session_does_not_expire() {
        let store = SessionStore::new(Duration::from_secs(10), 100);
        let watch = store.get_or_create("watched").unwrap().watch();
        let later = Instant::now() + Duration::from_secs(11);
        assert_eq!(store.expire_idle(later), 0);
        drop(watch);
        assert_eq!(store.expire_idle(later), 1);
    }

    #[tokio::test]
    async fn watchers_get_a_snapshot_then_every_step() {
        use tokio_stream::StreamExt;
        let store = SessionStore::new(Duration::from_secs(10), 100);
        let session = store.get_or_create("w").unwrap();
        let mut events = Box::pin(session.watch());
        assert!(events.next().await.unwrap().snapshot);
        let mut step = session.snapshot_event(Instant::now(), 0);
        step.snapshot = false;
        step.step_index = 4;
        session.publish(step);
        let got = tokio::time::timeout(Duration::from_secs(5), events.next())
            .await
            .unwrap()
            .unwrap();
        assert_eq!((got.snapshot, got.step_index), (false, 4));
    }

    #[test]
    fn corrections_expire_by_steps_or_time() {
        let now = Instant::now();
        let mut s = SessionState {
            correction: Some(Correction {
                motion: "move arm left".into(),
                steps_left: Some(0),
                expires_at: None,
            }),
            ..Default::default()
        };
        assert_eq!(s.active_correction(now), None);
        s.correction = Some(Correction {
            motion: "move arm left".into(),
            steps_left: None,
            expires_at: Some(now + Duration::from_secs(1)),
        });
        assert_eq!(s.active_correction(now).as_deref(), Some("move arm left"));
        assert_eq!(s.active_correction(now + Duration::from_secs(2)), None);
    }
}
