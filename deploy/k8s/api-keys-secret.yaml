# The API keys of the service (docs/internals.md, "API keys and tenants"): one tenant a line,
# the blake3 digest of each key, never the key. Create it from a file rather than editing this
# example:
#   printf %s "$KEY" | b3sum      # -> the digest for the line `acme blake3:<digest>`
#   kubectl create secret generic pdcmatch-api-keys --from-file=api-keys=./api-keys
# Replicas re-read the file when Kubernetes updates the mounted Secret (no restart).
apiVersion: v1
kind: Secret
metadata:
  name: pdcmatch-api-keys
  labels:
    app: pdcmatch
type: Opaque
stringData:
  api-keys: |
    # tenant  key digest                                                               limits
    example   blake3:0000000000000000000000000000000000000000000000000000000000000000   rate=20 concurrency=4
