# Not in kustomization.yaml: create the Secret from files instead of committing one, e.g.
#   openssl rand -hex 32 > snapshot-secret                # at least 32 bytes, the same for every replica
#   printf '%s\n' "$(openssl rand -hex 24)" > api-keys     # one key a line; "#" comments allowed
#   kubectl -n ride create secret generic ride-secrets --from-file=snapshot-secret --from-file=api-keys
# The replicas mount it at /etc/ride/secrets (server.snapshot_secret_file, server.api_keys_file).
apiVersion: v1
kind: Secret
metadata:
  name: ride-secrets
  namespace: ride
type: Opaque
stringData:
  snapshot-secret: "REPLACE-with-at-least-32-random-bytes-REPLACE-ME"
  api-keys: |
    # one API key a line
    REPLACE-with-a-key
