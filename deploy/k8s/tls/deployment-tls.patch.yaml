# TLS on every port of the replicas, with the probes over HTTPS. A strategic-merge
# patch of deploy/k8s/deployment.yaml (it is not applied by `kubectl apply -f
# deploy/k8s/`, which does not read subfolders):
#   kubectl create secret tls rth-tls --cert=server.pem --key=server.key
#   kubectl patch deployment rth --patch-file deploy/k8s/tls/deployment-tls.patch.yaml
# The certificate must name what clients and nginx (deploy/nginx/rth-tls.conf checks
# `rth-server`) connect to.
spec:
  template:
    spec:
      containers:
        - name: rth-server
          env:
            - {name: RTH_TLS_CERT, value: /etc/rth-tls/tls.crt}
            - {name: RTH_TLS_KEY, value: /etc/rth-tls/tls.key}
          readinessProbe:
            httpGet: {path: /readyz, port: http, scheme: HTTPS}
          livenessProbe:
            httpGet: {path: /healthz, port: http, scheme: HTTPS}
          startupProbe:
            httpGet: {path: /healthz, port: http, scheme: HTTPS}
          volumeMounts:
            - {name: tls, mountPath: /etc/rth-tls, readOnly: true}
      volumes:
        - name: tls
          secret: {secretName: rth-tls}
