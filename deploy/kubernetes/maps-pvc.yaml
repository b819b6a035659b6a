# The maps every replica serves, mounted read-only at /maps (RIDE_MAPS=room=/maps/room.ply).
# ReadOnlyMany needs a storage class that offers it (NFS, CephFS, a cloud file store); fill the
# volume once, e.g. from a pod that mounts it read-write (docs/operations.md, "Fleet deployment").
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: ride-maps
  labels:
    app.kubernetes.io/name: ride
    app.kubernetes.io/part-of: ride
spec:
  accessModes: ["ReadOnlyMany"]
  resources:
    requests:
      storage: 2Gi
