# Not in kustomization.yaml: per-call gRPC balancing by ingress-nginx (it tracks the Service's
# endpoints). ingress-nginx speaks HTTP/2 to clients over TLS only: give it a certificate.
apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: ride-grpc
  namespace: ride
  annotations:
    nginx.ingress.kubernetes.io/backend-protocol: "GRPC"
    nginx.ingress.kubernetes.io/proxy-body-size: "17m"        # 16 MiB messages (server.max_message_mb)
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3600"    # StreamFrames lasts as long as the robot streams
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3600"
    nginx.ingress.kubernetes.io/proxy-next-upstream: "error timeout"
spec:
  ingressClassName: nginx
  tls:
    - hosts: ["ride.example.com"]
      secretName: ride-tls
  rules:
    - host: ride.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: ride
                port:
                  name: grpc
