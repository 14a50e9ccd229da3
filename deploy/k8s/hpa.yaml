# Scale on queue depth: frame jobs waiting for the model thread. Latency grows
# with it before CPU shows anything useful. The metric reaches the HPA through
# the Prometheus adapter rule in prometheus-adapter.yaml.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: rth
  labels: {app.kubernetes.io/name: rth}
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: rth}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric: {name: rth_queue_depth}
        target: {type: AverageValue, averageValue: "8"}
  behavior:
    scaleDown:
      stabilizationWindowSeconds: 300
