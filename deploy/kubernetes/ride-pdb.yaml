# A voluntary disruption (node drain, cluster upgrade) keeps at least one replica serving.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: ride
  labels:
    app.kubernetes.io/name: ride
    app.kubernetes.io/part-of: ride
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: ride
      app.kubernetes.io/component: serve
