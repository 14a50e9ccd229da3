//! The model thread's scheduling rules; the first two are plain functions of
//! what it has measured, so they can be tested without a model:
//!
//! - **Idle wait.** An idle engine that receives a job waits up to
//!   `--max-wait-ms` for a batch to form only when jobs have lately been
//!   arriving closer together than that window (the running mean of the gaps
//!   between submissions); a lone robot's step starts at once.
//! - **Deferred next motions** (with `--next-motion-thread off`; otherwise
//!   those queries run on a thread of their own, `crate::motion_thread`). An
//!   asynchronous step's next-step motion query
//!   is not needed until the session's next step, one control period later,
//!   so it stays out of the decode batch while action rows are decoding and
//!   joins when no step row is live, when its session's next step is waiting
//!   for it, or once it has waited `--motion-defer-ms`; always within
//!   `--max-batch`.
//! - **Step rows first** (in `engine.rs`). While rows that a step's reply
//!   waits on are decoding, the engine takes no new frames: a frame's encoding
//!   costs about as much as a dozen decode steps at small batches, and a frame
//!   joined mid-decode makes every live row wait through it. Queued frames
//!   join together once those rows finish (at most one query's length of
//!   decode steps later; next-step motions do not hold them back). Measured at
//!   16 robots at 10 Hz: p50 9–10 ms flat and 26–66 ms async, against 80–109
//!   and 122–131 ms when frames joined between any two decode steps
//!   (`loadtest/RESULTS.md`).

use std::sync::atomic::{AtomicU64, Ordering};
use std::time::{Duration, Instant};

/// Weight of a new gap in the running mean.
const SMOOTHING: f64 = 0.2;

/// The running mean gap between job submissions; shared by the submitting
/// handlers and the model thread.
#[derive(Debug)]
pub struct ArrivalGaps {
    origin: Instant,
    /// Nanoseconds since `origin` of the last submission, plus one (0: none yet).
    last: AtomicU64,
    /// Mean gap in nanoseconds; `u64::MAX` until two submissions were seen.
    mean_ns: AtomicU64,
}

impl Default for ArrivalGaps {
    fn default() -> Self {
        Self {
            origin: Instant::now(),
            last: AtomicU64::new(0),
            mean_ns: AtomicU64::new(u64::MAX),
        }
    }
}

impl ArrivalGaps {
    pub fn record(&self, now: Instant) {
        let at = now.saturating_duration_since(self.origin).as_nanos() as u64 + 1;
        let previous = self.last.swap(at, Ordering::SeqCst);
        if previous == 0 {
            return;
        }
        let gap = at.saturating_sub(previous) as f64;
        let old = self.mean_ns.load(Ordering::SeqCst);
        let new = if old == u64::MAX {
            gap
        } else {
            old as f64 * (1.0 - SMOOTHING) + gap * SMOOTHING
        };
        self.mean_ns.store(new as u64, Ordering::SeqCst);
    }

    /// The running mean gap, once two submissions were seen.
    pub fn mean_gap(&self) -> Option<Duration> {
        match self.mean_ns.load(Ordering::SeqCst) {
            u64::MAX => None,
            ns => Some(Duration::from_nanos(ns)),
        }
    }

    /// Whether an idle engine should wait up to `max_wait` for more jobs.
    pub fn worth_waiting(&self, max_wait: Duration) -> bool {
        !max_wait.is_zero() && self.mean_gap().is_some_and(|gap| gap < max_wait)
    }
}

/// What the deferral rule looks at for one deferred next-motion query.
#[derive(Debug, Clone, Copy)]
pub struct Deferred {
    /// Its session's next step is waiting for it.
    pub wanted: bool,
    pub waited: Duration,
}

/// Which deferred next-motion queries join the decode batch now: the wanted
/// first, then the rest in order, while there is room; all of them when no
/// step row is live, else only those wanted or deferred for `defer`.
pub fn release(
    deferred: &[Deferred],
    step_rows_live: usize,
    room: usize,
    defer: Duration,
) -> Vec<usize> {
    let due = |d: &Deferred| step_rows_live == 0 || d.wanted || d.waited >= defer;
    let mut chosen: Vec<usize> = (0..deferred.len())
        .filter(|&i| deferred[i].wanted)
        .chain((0..deferred.len()).filter(|&i| !deferred[i].wanted && due(&deferred[i])))
        .take(room)
        .collect();
    chosen.sort_unstable();
    chosen
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn an_idle_engine_waits_only_when_jobs_arrive_closer_than_the_window() {
        let gaps = ArrivalGaps::default();
        let t = Instant::now();
        gaps.record(t);
        assert!(!gaps.worth_waiting(ms(2)), "one arrival says nothing");
        // One robot at 10 Hz: 100 ms apart.
        for i in 1..10 {
            gaps.record(t + ms(100 * i));
        }
        assert!(!gaps.worth_waiting(ms(2)));
        // Many robots: arrivals 0.5 ms apart pull the mean under 2 ms.
        let mut now = t + ms(1000);
        for _ in 0..40 {
            now += Duration::from_micros(500);
            gaps.record(now);
        }
        assert!(gaps.worth_waiting(ms(2)), "{:?}", gaps.mean_gap());
        assert!(
            !gaps.worth_waiting(Duration::ZERO),
            "--max-wait-ms 0 never waits"
        );
    }

    fn d(wanted: bool, waited_ms: u64) -> Deferred {
        Deferred {
            wanted,
            waited: ms(waited_ms),
        }
    }

    #[test]
    fn deferred_motions_wait_for_action_rows_unless_wanted_or_overdue() {
        let deferred = [d(false, 1), d(true, 1), d(false, 30)];
        assert_eq!(release(&deferred, 3, 10, ms(20)), vec![1, 2]);
        assert_eq!(
            release(&deferred, 0, 10, ms(20)),
            vec![0, 1, 2],
            "nothing else to decode"
        );
    }

    #[test]
    fn the_wanted_go_first_when_the_batch_is_nearly_full() {
        let deferred = [d(false, 30), d(false, 30), d(true, 0)];
        assert_eq!(release(&deferred, 5, 1, ms(20)), vec![2]);
        assert_eq!(release(&deferred, 5, 0, ms(20)), Vec::<usize>::new());
    }
}
