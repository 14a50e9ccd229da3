# Voluntary disruptions (node drains, upgrades) keep at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: rth
  labels: {app.kubernetes.io/name: rth}
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: rth}
