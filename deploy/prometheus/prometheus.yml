# Scrapes rth-server's /metrics (the HTTP port). In compose the target is the
# `rth` service; on Kubernetes use the pod discovery example in deploy/README.md.
global:
  scrape_interval: 5s
  evaluation_interval: 5s

rule_files:
  - rules.yml

scrape_configs:
  - job_name: rth
    metrics_path: /metrics
    static_configs:
      - targets: ["rth:8080"]
