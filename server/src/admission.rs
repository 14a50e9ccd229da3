//! Admission by expected wait: a frame job is refused at once when the work
//! ahead of it, at the model's measured cost per query row, would keep it
//! waiting past its deadline or past `--max-queue-wait-ms`; the refusal's
//! retry hint is the time that work takes to drain. Time a step already
//! spent before its job (behind its own session's earlier steps, waiting for
//! its previous step's motion) is charged against the queue-wait limit too.
//!
//! The engine decodes every live row together, so a job admitted now also
//! slows the jobs already in flight. Each admitted job therefore keeps the
//! time it is due by (its arrival plus the queue-wait limit, or its
//! deadline) until it is answered, and a new job is refused when the work it
//! adds would make the tightest of those jobs late.

use std::collections::BTreeSet;
use std::sync::atomic::{AtomicU64, AtomicUsize, Ordering};
use std::sync::{Arc, Mutex};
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
    /// What `ns_per_row` is computed from.
    cost_sums: Mutex<CostSums>,
    /// When each admitted, unanswered job is due, with a ticket number that
    /// tells apart jobs due at the same instant.
    due: Mutex<BTreeSet<(Instant, u64)>>,
    next_ticket: AtomicU64,
}

/// Decayed sums of model time and the query rows it finished.
#[derive(Debug, Default)]
struct CostSums {
    busy_ns: f64,
    rows: f64,
    at: Option<Instant>,
}

/// An admitted job's place among the jobs in flight; it leaves them when
/// dropped (answered, failed or cancelled).
#[derive(Debug)]
pub struct Admitted {
    admission: Arc<Admission>,
    key: (Instant, u64),
}

impl Drop for Admitted {
    fn drop(&mut self) {
        self.admission.due_times().remove(&self.key);
    }
}

/// How fast old cost measurements fade: by 1/e over this long, about one
/// wave of a loaded engine (a burst of new frames encoded, then decoded), so
/// the estimate follows this shared machine's swings in speed within a wave
/// or two (300 ms gave a tighter overload p99 than 1 s in the overload bench).
const COST_MEMORY: Duration = Duration::from_millis(300);
/// The shortest retry hint given.
const MIN_RETRY: Duration = Duration::from_millis(10);

impl Admission {
    pub fn new(max_wait: Duration) -> Self {
        Self {
            max_wait,
            queued_rows: AtomicUsize::new(0),
            live_rows: AtomicUsize::new(0),
            ns_per_row: AtomicU64::new(0),
            cost_sums: Mutex::new(CostSums::default()),
            due: Mutex::new(BTreeSet::new()),
            next_ticket: AtomicU64::new(0),
        }
    }

    fn due_times(&self) -> std::sync::MutexGuard<'_, BTreeSet<(Instant, u64)>> {
        // The set is valid after any panic: each operation on it is one call.
        self.due.lock().unwrap_or_else(|e| e.into_inner())
    }

    /// How long the rows ahead of a new job take to drain.
    pub fn drain_time(&self) -> Duration {
        let ahead = self.queued_rows.load(Ordering::SeqCst) + self.live_rows.load(Ordering::SeqCst);
        self.cost_of(ahead)
    }

    fn cost_of(&self, rows: usize) -> Duration {
        Duration::from_nanos(
            self.ns_per_row
                .load(Ordering::SeqCst)
                .saturating_mul(rows as u64),
        )
    }

    /// Time left to the job in flight that is due soonest and not yet late.
    fn tightest_slack(&self, now: Instant) -> Option<Duration> {
        self.due_times()
            .range((now, 0)..)
            .next()
            .map(|(due, _)| due.saturating_duration_since(now))
    }

    /// The retry hint when the work ahead, plus `own` model time, would not
    /// fit `budget` (capped by the queue-wait limit) or would make a job in
    /// flight late. A server with nothing ahead, or nothing measured yet,
    /// never refuses.
    fn refusal(&self, own: Duration, budget: Duration, now: Instant) -> Option<Duration> {
        let drain = self.drain_time();
        if drain.is_zero() {
            return None;
        }
        let mut limit = self.max_wait.min(budget);
        if let Some(slack) = self.tightest_slack(now) {
            limit = limit.min(slack);
        }
        (drain + own > limit).then(|| drain.max(MIN_RETRY))
    }

    /// The cheap check before any work is spent on a step that has `budget`
    /// left: is the work already ahead too much?
    pub fn check(&self, budget: Duration) -> Result<(), Duration> {
        self.check_at(budget, Instant::now())
    }

    fn check_at(&self, budget: Duration, now: Instant) -> Result<(), Duration> {
        self.refusal(Duration::ZERO, budget, now)
            .map_or(Ok(()), Err)
    }

    /// The longest a step may wait for its session's earlier steps and the model together.
    pub fn max_wait(&self) -> Duration {
        self.max_wait
    }

    /// Takes a job of `rows` query rows, whose step already `waited` since it
    /// arrived, if it can finish by `deadline`, within what is left of the
    /// queue-wait limit and without making a job in flight late, counting its
    /// rows as queued and keeping its due time until the returned
    /// [`Admitted`] is dropped; otherwise the retry hint.
    pub fn try_admit(
        self: &Arc<Self>,
        rows: usize,
        deadline: Instant,
        waited: Duration,
        now: Instant,
    ) -> Result<Admitted, Duration> {
        let left = self.max_wait.saturating_sub(waited);
        let budget = deadline.saturating_duration_since(now).min(left);
        if let Some(retry) = self.refusal(self.cost_of(rows), budget, now) {
            return Err(retry);
        }
        self.queued_rows.fetch_add(rows, Ordering::SeqCst);
        let key = (
            deadline.min(now + left),
            self.next_ticket.fetch_add(1, Ordering::SeqCst),
        );
        self.due_times().insert(key);
        Ok(Admitted {
            admission: self.clone(),
            key,
        })
    }

    /// A job of `rows` rows never reached the queue (it was full); one the
    /// model thread takes is [`Admission::taken`].
    pub fn dequeued(&self, rows: usize) {
        self.queued_rows.fetch_sub(rows, Ordering::SeqCst);
    }

    /// The model thread took a job of `rows` rows from the queue: they count
    /// as held until the thread next reports what it holds, so the work it is
    /// starting on stays in view while it encodes them.
    pub fn taken(&self, rows: usize) {
        self.queued_rows.fetch_sub(rows, Ordering::SeqCst);
        self.live_rows.fetch_add(rows, Ordering::SeqCst);
    }

    /// The model thread holds `rows` rows now.
    pub fn set_live(&self, rows: usize) {
        self.live_rows.store(rows, Ordering::SeqCst);
    }

    /// `busy` of model time finished `rows` query rows.
    pub fn record(&self, rows: usize, busy: Duration) {
        self.record_at(rows, busy, Instant::now());
    }

    /// The estimate is the ratio of sums that decay with time, not a running
    /// mean of per-round ratios: the engine works in rounds of very
    /// different sizes (a round that encodes many new frames finishes few
    /// rows, the decode steps after it finish many), and each round must
    /// count by its rows.
    fn record_at(&self, rows: usize, busy: Duration, now: Instant) {
        if rows == 0 {
            return;
        }
        let mut sums = self.cost_sums.lock().unwrap_or_else(|e| e.into_inner());
        let keep = sums.at.map_or(0.0, |at| {
            (-now.saturating_duration_since(at).as_secs_f64() / COST_MEMORY.as_secs_f64()).exp()
        });
        sums.busy_ns = sums.busy_ns * keep + busy.as_nanos() as f64;
        sums.rows = sums.rows * keep + rows as f64;
        sums.at = Some(now);
        let per_row = sums.busy_ns / sums.rows;
        self.ns_per_row
            .store(per_row.round().max(1.0) as u64, Ordering::SeqCst);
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
        let a = Arc::new(Admission::new(ms(100)));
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
        let a = Arc::new(Admission::new(ms(100)));
        let now = Instant::now();
        a.record(10, ms(50)); // 5 ms a row
        a.set_live(10); // 50 ms ahead
        assert!(
            a.try_admit(2, now + ms(2000), ms(0), now).is_ok(),
            "60 ms fits 100 ms"
        );
        // 12 rows ahead now: 60 ms; a 2-row job needs 70 ms > 65 ms of deadline.
        assert_eq!(a.try_admit(2, now + ms(65), ms(0), now).err(), Some(ms(60)));
        // More live rows: 100 + 10 ms > the 100 ms queue-wait limit.
        a.set_live(18);
        assert_eq!(
            a.try_admit(2, now + ms(2000), ms(0), now).err(),
            Some(ms(100))
        );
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
        let a = Arc::new(Admission::new(ms(100)));
        let now = Instant::now();
        a.record(10, ms(50)); // 5 ms a row
        a.set_live(6); // 30 ms ahead
        assert!(a.try_admit(2, now + ms(2000), ms(0), now).is_ok());
        a.dequeued(2);
        // The same job after 80 ms behind its session's earlier steps: 40 ms > 20 ms left.
        assert_eq!(
            a.try_admit(2, now + ms(2000), ms(80), now).err(),
            Some(ms(30))
        );
        // With nothing ahead the model is free, so a step that waited long still runs.
        a.set_live(0);
        assert!(a.try_admit(2, now + ms(2000), ms(500), now).is_ok());
    }

    #[test]
    fn the_cost_estimate_follows_new_measurements() {
        let a = Arc::new(Admission::new(ms(100)));
        let start = Instant::now();
        a.record_at(1, ms(10), start);
        a.set_live(1);
        assert_eq!(a.drain_time(), ms(10));
        for i in 1..=50 {
            a.record_at(1, ms(2), start + ms(100 * i));
        }
        let drain = a.drain_time();
        assert!(drain >= ms(2) && drain < ms(3), "{drain:?}");
    }

    #[test]
    fn the_cost_estimate_weighs_each_round_by_the_rows_it_finished() {
        let a = Arc::new(Admission::new(ms(100)));
        a.set_live(1);
        // A round that finished one row, then one as long that finished 99:
        // about 200 ms for 100 rows, not the mean of 100 and 1 ms a row.
        a.record(1, ms(100));
        a.record(99, ms(100));
        let per_row = a.drain_time();
        assert!(per_row > ms(1) && per_row < ms(3), "{per_row:?}");
    }

    #[test]
    fn a_job_in_flight_with_little_time_left_holds_back_work_that_would_make_it_late() {
        let a = Arc::new(Admission::new(ms(100)));
        let now = Instant::now();
        a.record(10, ms(50)); // 5 ms a row
        a.set_live(2); // 10 ms ahead
                       // This step waited 70 ms behind its session: 30 ms left, and 10 + 10 ms fits.
        let tight = a.try_admit(2, now + ms(2000), ms(70), now).unwrap();
        a.dequeued(2);
        a.set_live(6); // the model holds its rows now: 30 ms ahead
                       // A fresh job's own budget is 100 ms, but 30 + 10 ms would make the tight one late.
        assert_eq!(
            a.try_admit(2, now + ms(2000), ms(0), now).err(),
            Some(ms(30))
        );
        assert_eq!(a.check_at(ms(2000), now + ms(1)).err(), Some(ms(30)));
        // Once the tight job is late, holding others back cannot save it.
        assert!(a.try_admit(2, now + ms(2000), ms(0), now + ms(31)).is_ok());
        a.dequeued(2);
        // Answered, it holds nothing back.
        drop(tight);
        assert!(a.try_admit(2, now + ms(2000), ms(0), now).is_ok());
    }

    #[test]
    fn rows_the_model_thread_took_stay_in_view_until_it_reports_what_it_holds() {
        let a = Arc::new(Admission::new(ms(100)));
        let now = Instant::now();
        a.record(10, ms(50)); // 5 ms a row
        a.set_live(2);
        drop(a.try_admit(18, now + ms(2000), ms(0), now).unwrap());
        assert_eq!(a.drain_time(), ms(100));
        // Taken from the queue, the rows are being encoded: still work ahead.
        a.taken(18);
        assert_eq!(a.drain_time(), ms(100));
        assert_eq!(
            a.try_admit(2, now + ms(2000), ms(0), now).err(),
            Some(ms(100))
        );
        // The round is over and 4 rows are left.
        a.set_live(4);
        assert_eq!(a.drain_time(), ms(20));
    }
}
