# One machine: rth-server, Prometheus scraping it, Grafana with the rth board.
#   docker compose -f deploy/compose.yaml up --build
# gRPC on localhost:50051, HTTP on localhost:8080, Prometheus on localhost:9090,
# Grafana on localhost:3000 (admin/admin on first login; board "rth policy server").
# Ports are published on 127.0.0.1 only; change that deliberately.
services:
  rth:
    build:
      context: ..
      dockerfile: deploy/Dockerfile
    image: rth-server
    environment:
      RUST_LOG: info
      # RTH_AUTH_TOKENS_FILE: /run/secrets/rth-tokens   # to require bearer tokens
    ports:
      - "127.0.0.1:50051:50051"
      - "127.0.0.1:8080:8080"
    volumes:
      - rth-data:/var/lib/rth   # corrections.rthc survives restarts
    restart: unless-stopped
  prometheus:
    image: prom/prometheus:v2.53.0
    volumes:
      - ./prometheus:/etc/prometheus:ro
    command: ["--config.file=/etc/prometheus/prometheus.yml"]
    ports:
      - "127.0.0.1:9090:9090"
    depends_on: [rth]
  grafana:
    image: grafana/grafana:11.1.0
    volumes:
      - ./grafana/provisioning:/etc/grafana/provisioning:ro
      - ./grafana/rth.json:/var/lib/grafana/dashboards/rth.json:ro
    ports:
      - "127.0.0.1:3000:3000"
    depends_on: [prometheus]
volumes:
  rth-data:
