//! Admission by expected wait: a frame job is refused at once when the work
//! ahead of it, at the model's measured cost per query row, would keep it
//! waiting past its deadline or past `--max-queue-wait-ms`; the refusal's
//! retry hint is the time that work takes to drain. Time a step already
//! spent before its job (behind its own session's earlier steps, waiting for
//! its previous step's motion) is charged against the queue-wait limit too.

use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::time::{Duration, Instant};

/// Shared between request handlers (which ask) and the model thread (which
/// reports what is in flight and what it costs).
#[derive(Debug)]
pub struct Admission {
    max_wait: Duration,
    /// Query rows submitted and not yet taken by the model thread.
    queued_rows: AtomicUsize,
    /// Query rows the model thread holds (decoding or about to).
    live_rows: AtomicUsize,
    /// Measured model time per finished query row, in nanoseconds; 0 until
    /// the first measurement.
    ns_per_row: AtomicU64,
}

/// Weight of a new cost sample in the running estimate.
const SMOOTHING: f64 = 0.2;
/// The shortest retry hint given.
const MIN_RETRY: Duration = Duration::from_millis(10);

impl Admission {
    pub fn new(max_wait: Duration) -> Self {
        Self {
            max_wait,
            queued_rows: AtomicUsize::new(0),
            live_rows: AtomicUsize::new(0),
            ns_per_row: AtomicU64::new(0),
        }
    }

    /// How long the rows ahead of a new job take to drain.
    pub fn drain_time(&self) -> Duration {
        let ahead = self.queued_rows.load(Ordering::SeqCst) + self.live_rows.load(Ordering::SeqCst);
        Duration::from_nanos(
            self.ns_per_row
                .load(Ordering::SeqCst)
                .saturating_mul(ahead as u64),
        )
    }

    /// The retry hint when the work ahead, plus `own` model time, would not
    /// fit `budget` (capped by the queue-wait limit). A server with nothing
    /// ahead, or nothing measured yet, never refuses.
    fn refusal(&self, own: Duration, budget: Duration) -> Option<Duration> {
        let drain = self.drain_time();
        let budget = self.max_wait.min(budget);
        (!drain.is_zero() && drain + own > budget).then(|| drain.max(MIN_RETRY))
    }

    /// The cheap check before any work is spent on a step that has `budget`
    /// left: is the work already ahead too much?
    pub fn check(&self, budget: Duration) -> Result<(), Duration> {
        self.refusal(Duration::ZERO, budget).map_or(Ok(()), Err)
    }

    /// The longest a step may wait for its session's earlier steps and the model together.
    pub fn max_wait(&self) -> Duration {
        self.max_wait
    }

    /// Takes a job of `rows` query rows, whose step already `waited` since it
    /// arrived, if it can finish by `deadline` and within
    /// what is left of the queue-wait limit, counting its rows as queued;
    /// otherwise the retry hint.
    pub fn try_admit(
        &self,
        rows: usize,
        deadline: Instant,
        waited: Duration,
        now: Instant,
    ) -> Result<(), Duration> {
        let own = Duration::from_nanos(self.ns_per_row.load(Ordering::SeqCst) * rows as u64);
        let budget = deadline
            .saturating_duration_since(now)
            .min(self.max_wait.saturating_sub(waited));
        if let Some(retry) = self.refusal(own, budget) {
            return Err(retry);
        }
        self.queued_rows.fetch_add(rows, Ordering::SeqCst);
        Ok(())
    }

    /// A job of `rows` rows left the queue: the model thread took it, or it
    /// never reached the queue.
    pub fn dequeued(&self, rows: usize) {
        self.queued_rows.fetch_sub(rows, Ordering::SeqCst);
    }

    /// The model thread holds `rows` rows now.
    pub fn set_live(&self, rows: usize) {
        self.live_rows.store(rows, Ordering::SeqCst);
    }

    /// `busy` of model time finished `rows` query rows.
    pub fn record(&self, rows: usize, busy: Duration) {
        if rows == 0 {
            return;
        }
        let sample = busy.as_nanos() as f64 / rows as f64;
        let old = self.ns_per_row.load(Ordering::SeqCst);
        let new = if old == 0 {
            sample
        } else {
            old as f64 * (1.0 - SMOOTHING) + sample * SMOOTHING
        };
        self.ns_per_row
            .store(new.round().max(1.0) as u64, Ordering::SeqCst);
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn ms(v: u64) -> Duration {
        Duration::from_millis(v)
    }

    #[test]
    fn an_idle_or_unmeasured_server_admits_everything() {
        let a = Admission::new(ms(100));
        let now = Instant::now();
        assert!(
            a.try_admit(2, now + ms(1), ms(0), now).is_ok(),
            "nothing measured yet"
        );
        a.dequeued(2);
        a.record(2, ms(10));
        assert!(
            a.try_admit(2, now + ms(1), ms(0), now).is_ok(),
            "nothing ahead"
        );
    }

    #[test]
    fn a_job_that_would_wait_past_its_budget_is_refused_with_the_drain_time() {
        let a = Admission::new(ms(100));
        let now = Instant::now();
        a.record(10, ms(50)); // 5 ms a row
        a.set_live(10); // 50 ms ahead
        assert!(
            a.try_admit(2, now + ms(2000), ms(0), now).is_ok(),
            "60 ms fits 100 ms"
        );
        // 12 rows ahead now: 60 ms; a 2-row job needs 70 ms > 65 ms of deadline.
        assert_eq!(a.try_admit(2, now + ms(65), ms(0), now), Err(ms(60)));
        // More live rows: 100 + 10 ms > the 100 ms queue-wait limit.
        a.set_live(18);
        assert_eq!(a.try_admit(2, now + ms(2000), ms(0), now), Err(ms(100)));
        assert!(
            a.check(ms(2000)).is_ok(),
            "100 ms ahead fits the 100 ms limit"
        );
        assert_eq!(a.check(ms(99)), Err(ms(100)), "but not a 99 ms deadline");
        // The queue drains: admitted again.
        a.dequeued(2);
        a.set_live(0);
        assert!(a.try_admit(2, now + ms(2000), ms(0), now).is_ok());
    }

    #[test]
    fn time_waited_behind_the_session_counts_against_the_queue_wait_limit() {
        let a = Admission::new(ms(100));
        let now = Instant::now();
        a.record(10, ms(50)); // 5 ms a row
        a.set_live(6); // 30 ms ahead
        assert!(a.try_admit(2, now + ms(2000), ms(0), now).is_ok());
        a.dequeued(2);
        // The same job after 80 ms behind its session's earlier steps: 40 ms > 20 ms left.
        assert_eq!(a.try_admit(2, now + ms(2000), ms(80), now), Err(ms(30)));
        // With nothing ahead the model is free, so a step that waited long still runs.
        a.set_live(0);
        assert!(a.try_admit(2, now + ms(2000), ms(500), now).is_ok());
    }

    #[test]
    fn the_cost_estimate_follows_new_measurements() {
        let a = Admission::new(ms(100));
        a.record(1, ms(10));
        a.set_live(1);
        assert_eq!(a.drain_time(), ms(10));
        for _ in 0..50 {
            a.record(1, ms(2));
        }
        let drain = a.drain_time();
        assert!(drain >= ms(2) && drain < ms(3), "{drain:?}");
    }
}
