# `ride`: the cluster IP Service of the replicas (gRPC 50051, HTTP 8080). A ClusterIP balances
# connections, not calls: a gRPC client keeps one HTTP/2 connection and sends every call to the
# replica behind it. For per-call balancing use an L7 balancer (ingress-nginx with
# backend-protocol GRPC: ingress-nginx.example.yaml; a service mesh; deploy/nginx/ride.conf.template)
# or client-side balancing over `ride-headless` below:
#   grpc.insecure_channel("dns:///ride-headless.ride.svc.cluster.local:50051",
#                         options=[("grpc.lb_policy_name", "round_robin")])
apiVersion: v1
kind: Service
metadata:
  name: ride
  labels:
    app.kubernetes.io/name: ride
    app.kubernetes.io/part-of: ride
spec:
  selector:
    app.kubernetes.io/name: ride
    app.kubernetes.io/component: serve
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
    - name: http
      port: 8080
      targetPort: http
      appProtocol: http
---
# `ride-headless`: one DNS A record per ready replica, for client-side round_robin (above). Not
# ready (starting, draining) replicas are left out.
apiVersion: v1
kind: Service
metadata:
  name: ride-headless
  labels:
    app.kubernetes.io/name: ride
    app.kubernetes.io/part-of: ride
spec:
  clusterIP: None
  publishNotReadyAddresses: false
  selector:
    app.kubernetes.io/name: ride
    app.kubernetes.io/component: serve
  ports:
    - name: grpc
      port: 50051
      targetPort: grpc
      appProtocol: kubernetes.io/h2c
