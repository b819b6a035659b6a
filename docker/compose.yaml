# One replica:   docker compose -f docker/compose.yaml up --build                  (from the repository root)
# A fleet:       docker compose -f docker/compose.yaml --profile fleet up --build nginx
#
# Put maps in maps/ at the repository root (e.g. maps/room.ply). Paths here are relative to this file.
# `serve`: one replica, gRPC on :50051, the HTTP app / dashboard on :8080.
# The fleet (profile "fleet"): replicas ride-a and ride-b sharing one Redis (every session's state
# and lease: either replica serves any session) and one snapshot secret (create it first:
# `mkdir -p out/secrets && openssl rand -hex 32 > out/secrets/snapshot-secret`;
# out/ is git- and docker-ignored; the file must be readable by the image's user, uid 10001), behind nginx
# (deploy/nginx/ride.conf.template) on :50052 (gRPC, each call balanced) and :8081 (HTTP).
x-ride: &ride
  build:
    context: ..
    dockerfile: docker/Dockerfile.serve
  image: ride-serve
  volumes:
    - type: bind
      source: ../maps
      target: /maps
      read_only: true
  restart: unless-stopped

x-ride-fleet-env: &ride-fleet-env
  RIDE_MAPS: "room=/maps/room.ply"
  RIDE_GRPC_PORT: "50051"
  RIDE_HTTP_PORT: "8080"
  RIDE_MAX_SESSIONS: "16"
  RIDE_API_KEYS: "${RIDE_API_KEYS:-}"
  RIDE_STATE_STORE: "redis://redis:6379/0"
  RIDE_LEASE_TTL_S: "3"
  RIDE_DRAIN_TIMEOUT_S: "10"
  RIDE_SNAPSHOT_SECRET_FILE: /run/secrets/ride_snapshot_secret

services:
  serve:
    <<: *ride
    ports:
      - "50051:50051"
      - "8080:8080"
    environment:
      RIDE_MAPS: "room=/maps/room.ply"
      RIDE_GRPC_PORT: "50051"
      RIDE_HTTP_PORT: "8080"
      RIDE_MAX_SESSIONS: "16"
      # comma-separated; empty = no API keys. TLS: mount certificates and set both files.
      RIDE_API_KEYS: "${RIDE_API_KEYS:-}"
      # RIDE_TLS_CERT_FILE: /certs/server.pem
      # RIDE_TLS_KEY_FILE: /certs/server.key

  redis:
    profiles: [fleet]
    image: redis:7
    command: ["redis-server", "--save", "", "--appendonly", "no"]
    healthcheck:
      test: ["CMD", "redis-cli", "ping"]
      interval: 5s
      timeout: 3s
      retries: 5
    restart: unless-stopped

  ride-a:
    <<: *ride
    profiles: [fleet]
    environment:
      <<: *ride-fleet-env
      RIDE_REPLICA_ID: ride-a
    secrets: [ride_snapshot_secret]
    # SIGTERM drains (health NOT_SERVING, in-flight frames answered, states flushed, leases
    # released); give it more than server.drain_timeout_s before SIGKILL
    stop_grace_period: 30s
    depends_on:
      redis:
        condition: service_healthy

  ride-b:
    <<: *ride
    profiles: [fleet]
    environment:
      <<: *ride-fleet-env
      RIDE_REPLICA_ID: ride-b
    secrets: [ride_snapshot_secret]
    stop_grace_period: 30s
    depends_on:
      redis:
        condition: service_healthy

  nginx:
    profiles: [fleet]
    image: nginx:1.27
    # the image renders /etc/nginx/templates/*.template into /etc/nginx/conf.d/ with these values
    environment:
      LISTEN_PORT: "50051"
      UPSTREAMS: "server ride-a:50051 max_fails=1 fail_timeout=5s; server ride-b:50051 max_fails=1 fail_timeout=5s;"
      HTTP_LISTEN_PORT: "8080"
      HTTP_UPSTREAMS: "server ride-a:8080 max_fails=1 fail_timeout=5s; server ride-b:8080 max_fails=1 fail_timeout=5s;"
    volumes:
      - type: bind
        source: ../deploy/nginx/ride.conf.template
        target: /etc/nginx/templates/ride.conf.template
        read_only: true
    ports:
      - "50052:50051"
      - "8081:8080"
    depends_on:
      - ride-a
      - ride-b
    restart: unless-stopped

secrets:
  ride_snapshot_secret:
    file: ../out/secrets/snapshot-secret
