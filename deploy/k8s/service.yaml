# One address for the fleet. For session affinity put the nginx config of
# deploy/nginx/ (consistent hashing on x-rth-session) in front of this Service's
# pods; plain kube-proxy balances per connection.
apiVersion: v1
kind: Service
metadata:
  name: rth
  labels: {app.kubernetes.io/name: rth}
spec:
  selector: {app.kubernetes.io/name: rth}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: kubernetes.io/h2c}
    - {name: http, port: 8080, targetPort: http, appProtocol: http}
