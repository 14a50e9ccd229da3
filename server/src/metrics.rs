//! Every metric the server exports, declared once with its description and
//! buckets (latencies from 0.5 ms to 2 s in steps of 8 %, for control loops).

use std::sync::OnceLock;

use metrics_exporter_prometheus::{Matcher, PrometheusBuilder, PrometheusHandle};

pub const STEP_DURATION: &str = "rth_step_duration_seconds";
pub const QUERY_DURATION: &str = "rth_query_duration_seconds";
pub const QUEUE_WAIT: &str = "rth_queue_wait_seconds";
pub const BATCH_SIZE: &str = "rth_batch_size";
pub const QUEUE_DEPTH: &str = "rth_queue_depth";
pub const ACTIVE_SESSIONS: &str = "rth_active_sessions";
/// 1 when `/readyz` would answer ready, at the moment of the scrape.
pub const READY: &str = "rth_ready";
pub const OPENPI_CONNECTIONS: &str = "rth_openpi_connections";
pub const DECODED_TOKENS: &str = "rth_decoded_tokens_total";
pub const CORRECTIONS: &str = "rth_corrections_total";
/// The `kind` label of [`CORRECTIONS`]: how the operator steered the step.
pub const CORRECTION_KINDS: [&str; 2] = ["language", "teleop"];
pub const DROPPED_EXPIRED: &str = "rth_dropped_expired_total";
pub const DROPPED_CANCELLED: &str = "rth_dropped_cancelled_total";
pub const REJECTED_OVERLOAD: &str = "rth_rejected_overload_total";
pub const ERRORS: &str = "rth_errors_total";
pub const BATCH_DECISIONS: &str = "rth_batch_decisions_total";
pub const MODEL_ROUNDS: &str = "rth_model_rounds_total";
pub const OPEN_CONNECTIONS: &str = "rth_open_connections";
pub const CONNECTIONS_REFUSED: &str = "rth_connections_refused_total";
pub const CONNECTIONS_CLOSED: &str = "rth_connections_closed_total";
pub const ACCEPT_ERRORS: &str = "rth_accept_errors_total";
pub const MOTION_WAIT: &str = "rth_motion_wait_seconds";
pub const MOTION_WAITS: &str = "rth_motion_waits_total";
pub const MOTION_DRAFTS: &str = "rth_motion_drafts_total";

/// Bounds grow by this factor: a quantile Prometheus interpolates within a
/// bucket is then off by less than this share of its value.
const LATENCY_BUCKET_GROWTH: f64 = 1.08;

/// 0.5 ms to past 2 s, each bound `LATENCY_BUCKET_GROWTH` times the last.
fn latency_buckets() -> Vec<f64> {
    let mut bounds = vec![0.0005];
    while *bounds.last().expect("non-empty") < 2.0 {
        let next = bounds.last().expect("non-empty") * LATENCY_BUCKET_GROWTH;
        // Six significant digits keep the `le` labels readable.
        bounds.push(format!("{next:.6}").parse().expect("a number"));
    }
    bounds
}
const BATCH_BUCKETS: &[f64] = &[1.0, 2.0, 4.0, 8.0, 16.0, 32.0, 64.0, 128.0];

/// Installs the process-wide Prometheus recorder once and returns its handle.
pub fn install() -> PrometheusHandle {
    static HANDLE: OnceLock<PrometheusHandle> = OnceLock::new();
    HANDLE
        .get_or_init(|| {
            let handle = PrometheusBuilder::new()
                .set_buckets_for_metric(Matcher::Suffix("_seconds".into()), &latency_buckets())
                .expect("buckets are non-empty")
                .set_buckets_for_metric(Matcher::Full(BATCH_SIZE.into()), BATCH_BUCKETS)
                .expect("buckets are non-empty")
                .install_recorder()
                .expect("no other metrics recorder is installed");
            describe();
            register_at_zero();
            handle
        })
        .clone()
}

/// Counters appear in `/metrics` from start-up, at zero with their usual
/// labels, so a dashboard or an alert on them never sees "no data".
fn register_at_zero() {
    for kind in CORRECTION_KINDS {
        metrics::counter!(CORRECTIONS, "kind" => kind).absolute(0);
    }
    for name in [
        DECODED_TOKENS,
        DROPPED_EXPIRED,
        DROPPED_CANCELLED,
        REJECTED_OVERLOAD,
    ] {
        metrics::counter!(name).absolute(0);
    }
    metrics::gauge!(OPENPI_CONNECTIONS).set(0.0);
    for code in crate::error::CODE_NAMES {
        metrics::counter!(ERRORS, "code" => *code).absolute(0);
    }
    for reason in ["full", "wait_expired", "idle", "joined"] {
        metrics::counter!(BATCH_DECISIONS, "reason" => reason).absolute(0);
    }
    for mode in crate::validation::MODE_NAMES {
        metrics::counter!(MODEL_ROUNDS, "mode" => *mode).absolute(0);
    }
    for outcome in ["ready", "waited", "failed"] {
        metrics::counter!(MOTION_WAITS, "outcome" => outcome).absolute(0);
    }
    for outcome in ["accepted", "rejected"] {
        metrics::counter!(MOTION_DRAFTS, "outcome" => outcome).absolute(0);
    }
    for reason in ["idle", "no_request"] {
        metrics::counter!(CONNECTIONS_CLOSED, "reason" => reason).absolute(0);
    }
}

fn describe() {
    use metrics::{describe_counter, describe_gauge, describe_histogram, Unit};
    describe_histogram!(
        STEP_DURATION,
        Unit::Seconds,
        "Server time of one robot step, by querying mode"
    );
    describe_histogram!(
        QUERY_DURATION,
        Unit::Seconds,
        "Model time of a frame's queries, by query kind (motion, action, next_motion: from its frame's encoding to decoded)"
    );
    describe_histogram!(
        MOTION_WAIT,
        Unit::Seconds,
        "Time an async step waited for its previous step's motion, still decoding (0 when ready)"
    );
    describe_counter!(
        MOTION_WAITS,
        Unit::Count,
        "Async steps by whether the previous step's motion was ready (ready, waited, failed)"
    );
    describe_counter!(
        MOTION_DRAFTS,
        Unit::Count,
        "Motion queries checked against the session's last motion in one decoder pass, by outcome (accepted: no decode steps; rejected: decoded step by step)"
    );
    describe_histogram!(
        QUEUE_WAIT,
        Unit::Seconds,
        "Time a frame's queries waited in the scheduler queue"
    );
    describe_histogram!(BATCH_SIZE, Unit::Count, "Rows in each batched decode step");
    describe_gauge!(
        QUEUE_DEPTH,
        Unit::Count,
        "Frame jobs waiting for the model thread"
    );
    describe_gauge!(ACTIVE_SESSIONS, Unit::Count, "Sessions not yet expired");
    describe_gauge!(READY, "1 when the server is ready for steps (as /readyz)");
    describe_gauge!(
        OPENPI_CONNECTIONS,
        Unit::Count,
        "Open openpi websocket connections"
    );
    describe_counter!(DECODED_TOKENS, Unit::Count, "Tokens decoded");
    describe_counter!(
        CORRECTIONS,
        Unit::Count,
        "Steered steps recorded, by kind (language correction or teleop)"
    );
    describe_counter!(
        DROPPED_EXPIRED,
        Unit::Count,
        "Frame jobs dropped because their deadline passed before a model round"
    );
    describe_counter!(
        DROPPED_CANCELLED,
        Unit::Count,
        "Frame jobs dropped because their caller had gone, before or during decoding"
    );
    describe_counter!(
        REJECTED_OVERLOAD,
        Unit::Count,
        "Requests rejected because the queue was full"
    );
    describe_counter!(ERRORS, Unit::Count, "Errors returned, by code");
    describe_counter!(
        BATCH_DECISIONS,
        Unit::Count,
        "Batch formations, by reason (full, wait_expired, idle, joined)"
    );
    describe_counter!(
        MODEL_ROUNDS,
        Unit::Count,
        "Model rounds run for steps, by mode"
    );
    describe_gauge!(
        OPEN_CONNECTIONS,
        Unit::Count,
        "Open TCP connections, by listener (grpc, http, openpi)"
    );
    describe_counter!(
        CONNECTIONS_REFUSED,
        Unit::Count,
        "Connections refused at --max-connections, by listener"
    );
    describe_counter!(
        CONNECTIONS_CLOSED,
        Unit::Count,
        "Connections closed by the server's watchdog, by reason (idle, no_request)"
    );
    describe_counter!(
        ACCEPT_ERRORS,
        Unit::Count,
        "Failed accepts (such as running out of file descriptors), by listener; each backs off"
    );
}

#[cfg(test)]
mod tests {
    #[test]
    fn latency_buckets_span_control_loops_in_small_steps() {
        let b = super::latency_buckets();
        assert!(b[0] <= 0.001 && *b.last().unwrap() >= 2.0, "{b:?}");
        assert!(
            b.windows(2).all(|w| w[1] > w[0] && w[1] / w[0] <= 1.081),
            "{b:?}"
        );
        assert!(b.len() < 120, "{} buckets", b.len());
    }
}
