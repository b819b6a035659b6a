# docker compose -f docker/compose.yaml up --build        (from the repository root)
# Put maps in maps/ at the repository root (e.g. maps/room.ply); gRPC on :50051, the HTTP app /
# dashboard on :8080. Paths here are relative to this file.
services:
  serve:
    build:
      context: ..
      dockerfile: docker/Dockerfile.serve
    image: ride-serve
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
    volumes:
      - type: bind
        source: ../maps
        target: /maps
        read_only: true
    restart: unless-stopped
