# Server settings, as the RTH_* environment variables of rth-server's flags.
apiVersion: v1
kind: ConfigMap
metadata:
  name: rth-config
  labels: {app.kubernetes.io/name: rth}
data:
  RTH_GRPC_ADDR: "0.0.0.0:50051"
  RTH_HTTP_ADDR: "0.0.0.0:8080"
  RTH_MODEL_THREADS: "1"
  RTH_MAX_BATCH: "64"
  RTH_MAX_WAIT_MS: "2"
  RTH_QUEUE_CAPACITY: "256"
  RTH_DEFAULT_DEADLINE_MS: "2000"
  RTH_SESSION_IDLE_SECS: "600"
  RTH_CORRECTIONS: "/var/lib/rth/corrections.rthc"
  RUST_LOG: "info"
