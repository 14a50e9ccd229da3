# rth-server replicas. Sessions live on the replica that serves them; a robot that
# lands elsewhere continues from the resume state its client sends back, so any
# replica can take any session (deploy/README.md, "Affinity and failover").
apiVersion: apps/v1
kind: Deployment
metadata:
  name: rth
  labels: {app.kubernetes.io/name: rth}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: rth}
  strategy:
    rollingUpdate: {maxUnavailable: 0, maxSurge: 1}
  template:
    metadata:
      labels: {app.kubernetes.io/name: rth}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # SIGTERM: the server stops accepting, answers what is in flight, exits.
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        fsGroup: 10001
      containers:
        - name: rth-server
          image: rth-server:latest  # docker build -f deploy/Dockerfile -t rth-server .
          imagePullPolicy: IfNotPresent
          envFrom:
            - configMapRef: {name: rth-config}
          env:
            - name: RTH_AUTH_TOKENS_FILE
              value: /etc/rth/tokens
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: http, containerPort: 8080}
          # One model thread (RTH_MODEL_THREADS) keeps one core busy under load
          # (loadtest/RESULTS.md); resident memory was 24 MiB after 2,500 steps.
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "2", memory: 1Gi}
          readinessProbe:
            httpGet: {path: /readyz, port: http}
            periodSeconds: 2
            failureThreshold: 2
          livenessProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 10
            failureThreshold: 3
          startupProbe:
            httpGet: {path: /healthz, port: http}
            periodSeconds: 1
            failureThreshold: 60
          lifecycle:
            # Leave time for the Service to drop this pod before SIGTERM arrives.
            preStop:
              exec: {command: ["sleep", "5"]}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: ["ALL"]}
          volumeMounts:
            - {name: tokens, mountPath: /etc/rth, readOnly: true}
            - {name: data, mountPath: /var/lib/rth}
      volumes:
        - name: tokens
          secret: {secretName: rth-tokens}
        # Corrections are recorded per replica. An emptyDir loses them with the pod:
        # use a PersistentVolumeClaim (or a StatefulSet) where they must be kept.
        - name: data
          emptyDir: {}
