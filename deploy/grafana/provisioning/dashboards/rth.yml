apiVersion: 1
providers:
  - name: rth
    folder: rth
    type: file
    options:
      path: /var/lib/grafana/dashboards
