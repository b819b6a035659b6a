# The RIDE replicas: `ride serve` (image ride-serve, docker/Dockerfile.serve), two of them sharing
# one Redis (every session's state and lease), one snapshot secret and the same maps. Any replica
# serves any session; a replica that dies leaves its sessions to the others after its lease runs
# out (server.lease_ttl_s). docs/operations.md, "Fleet deployment".
#
# Stop sequence (terminationGracePeriodSeconds 30 covers it): the pod is marked terminating and
# leaves the Service's endpoints -> preStop sleeps 5 s, so every proxy and kube-proxy has seen it
# go -> SIGTERM: health NOT_SERVING at once, in-flight frames are answered (at most
# server.drain_timeout_s, 10 s), states flushed to Redis, leases released -> exit 0.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: ride
  labels:
    app.kubernetes.io/name: ride
    app.kubernetes.io/component: serve
    app.kubernetes.io/part-of: ride
spec:
  replicas: 2
  revisionHistoryLimit: 5
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxSurge: 1
      maxUnavailable: 0        # a new replica is ready before an old one drains
  selector:
    matchLabels:
      app.kubernetes.io/name: ride
      app.kubernetes.io/component: serve
  template:
    metadata:
      labels:
        app.kubernetes.io/name: ride
        app.kubernetes.io/component: serve
        app.kubernetes.io/part-of: ride
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # no RIDE_SERVICE_HOST, RIDE_PORT, ... from the Service `ride` (the configuration skips
      # them anyway; an unknown RIDE_* variable would stop start-up)
      enableServiceLinks: false
      terminationGracePeriodSeconds: 30
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001       # the image's user `ride`
        runAsGroup: 10001
        fsGroup: 10001         # the mounted Secret's files are readable by the group
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels:
              app.kubernetes.io/name: ride
              app.kubernetes.io/component: serve
      containers:
        - name: ride
          image: ride-serve
          imagePullPolicy: IfNotPresent
          args: ["ride", "serve", "--host", "0.0.0.0"]
          env:
            - name: RIDE_REPLICA_ID          # server.replica_id: the pod's name in the state store
              valueFrom:
                fieldRef:
                  fieldPath: metadata.name
            - name: RIDE_STATE_STORE
              value: redis://redis:6379/0
            - name: RIDE_LEASE_TTL_S
              value: "3"
            - name: RIDE_DRAIN_TIMEOUT_S
              value: "10"
            - name: RIDE_MAPS
              value: room=/maps/room.ply
            - name: RIDE_GRPC_PORT
              value: "50051"
            - name: RIDE_HTTP_PORT
              value: "8080"
            - name: RIDE_MAX_SESSIONS
              value: "8"
            - name: RIDE_THREADS
              value: "2"
            - name: RIDE_SNAPSHOT_SECRET_FILE
              value: /etc/ride/secrets/snapshot-secret
            - name: RIDE_API_KEYS_FILE
              value: /etc/ride/secrets/api-keys
            - name: RIDE_LOG_FORMAT
              value: json
          ports:
            - name: grpc
              containerPort: 50051
            - name: http
              containerPort: 8080
          # the native gRPC probe (Kubernetes >= 1.24) asks grpc.health.v1.Health/Check over
          # plaintext; with server.tls_* set use an exec probe instead
          startupProbe:              # the runtime loads and runs one warm-up frame: up to 2 min
            grpc:
              port: 50051
              service: ride.v1.Ride
            periodSeconds: 2
            failureThreshold: 60
            timeoutSeconds: 2
          readinessProbe:            # NOT_SERVING from SIGTERM on: out of the endpoints at once
            grpc:
              port: 50051
              service: ride.v1.Ride
            periodSeconds: 2
            failureThreshold: 1
            successThreshold: 1
            timeoutSeconds: 2
          livenessProbe:             # the process answers; tolerant, a busy replica is not dead
            grpc:
              port: 50051
              service: ""
            periodSeconds: 10
            failureThreshold: 6
            timeoutSeconds: 5
          lifecycle:
            preStop:                 # let the endpoint removal reach every proxy before SIGTERM
              exec:
                command: ["sleep", "5"]
          # a replica: about 350 MB resident with one session streaming, + 25-40 MB per further
          # streaming session (961 MB with 8 sessions on the ICL map's 284k Gaussians;
          # docs/RESULTS.md, "Service under load"), more for larger maps. 2 cores step 8 robots at
          # 2 frames/s of 640x480 (the realtime preset; server.step_workers = the usable cores)
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              memory: 3Gi
          securityContext:
            allowPrivilegeEscalation: false
            capabilities:
              drop: ["ALL"]
          volumeMounts:
            - name: maps
              mountPath: /maps
              readOnly: true
            - name: secrets
              mountPath: /etc/ride/secrets
              readOnly: true
      volumes:
        - name: maps
          persistentVolumeClaim:
            claimName: ride-maps
            readOnly: true
        - name: secrets
          secret:
            secretName: ride-secrets
            defaultMode: 0440
