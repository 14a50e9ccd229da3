# Alerts for an rth fleet. Thresholds: a 10 Hz control loop has 100 ms per step;
# the benchmarks (loadtest/RESULTS.md) put a healthy p99 well under 50 ms.
groups:
  - name: rth
    rules:
      - alert: RthStepLatencyHigh
        # p99 step latency over 5 minutes above 100 ms: robots miss control periods.
        expr: histogram_quantile(0.99, sum by (job, instance, le) (rate(rth_step_duration_seconds_bucket[5m]))) > 0.1
        for: 5m
        labels:
          severity: warning
        annotations:
          summary: "rth p99 step latency {{ $value | humanizeDuration }} on {{ $labels.instance }}"
          description: "Steps take longer than a 10 Hz control period. Add replicas or lower --max-batch."
      - alert: RthRejectingSteps
        # Sustained overload refusals (retry-after): capacity is short.
        expr: sum by (job, instance) (rate(rth_rejected_overload_total[5m])) > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "rth refuses {{ $value | humanize }} steps/s for overload on {{ $labels.instance }}"
          description: "The queue is full or steps would miss their deadline. Scale out."
      - alert: RthDeadlineDrops
        expr: sum by (job, instance) (rate(rth_dropped_expired_total[5m])) > 0.1
        for: 10m
        labels:
          severity: warning
        annotations:
          summary: "rth drops {{ $value | humanize }} expired steps/s on {{ $labels.instance }}"
          description: "Steps waited past their deadline in the queue."
      - alert: RthInternalErrors
        expr: sum by (job, instance) (rate(rth_errors_total{code="internal"}[5m])) > 0
        for: 5m
        labels:
          severity: critical
        annotations:
          summary: "rth returns internal errors on {{ $labels.instance }}"
          description: "A bug or a failing disk (corrections). Read the server log."
      - alert: RthNotReady
        # Down, or up but not ready (model not loaded, or shutting down).
        expr: up{job="rth"} == 0 or rth_ready == 0
        for: 1m
        labels:
          severity: critical
        annotations:
          summary: "rth replica {{ $labels.instance }} is down or not ready"
          description: "Prometheus cannot scrape it, or its /readyz fails. Its robots fail over to other replicas."
