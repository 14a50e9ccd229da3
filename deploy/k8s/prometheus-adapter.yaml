# The rule prometheus-adapter (kubernetes-sigs/prometheus-adapter) needs to serve
# rth_queue_depth as a per-pod custom metric; merge it into the adapter's config
# (this ConfigMap is the one its Helm chart and manifests mount as config.yaml).
apiVersion: v1
kind: ConfigMap
metadata:
  name: adapter-config
  namespace: monitoring
data:
  config.yaml: |
    rules:
      - seriesQuery: 'rth_queue_depth{namespace!="",pod!=""}'
        resources:
          overrides:
            namespace: {resource: namespace}
            pod: {resource: pod}
        name: {as: rth_queue_depth}
        metricsQuery: 'avg_over_time(<<.Series>>{<<.LabelMatchers>>}[1m])'
