# Optional: drop it from kustomization.yaml (and change `namespace:` there) to deploy elsewhere.
apiVersion: v1
kind: Namespace
metadata:
  name: ride
  labels:
    app.kubernetes.io/part-of: ride
