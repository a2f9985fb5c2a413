# The state every pdcmatch replica shares (jobs, uploads, idempotency keys): one Redis with
# an append-only file on a persistent volume. For production prefer a managed Redis or Valkey
# (with a replica and automatic failover); then skip this file and put its URL in the Secret
# `pdcmatch-redis` (see deployment.yaml), e.g.
#   kubectl create secret generic pdcmatch-redis --from-literal=url=rediss://:PASSWORD@HOST:6380/0
# For this in-cluster Redis:
#   kubectl create secret generic pdcmatch-redis --from-literal=url=redis://pdcmatch-redis:6379/0
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: pdcmatch-redis
  labels:
    app: pdcmatch-redis
spec:
  serviceName: pdcmatch-redis
  replicas: 1
  selector:
    matchLabels:
      app: pdcmatch-redis
  template:
    metadata:
      labels:
        app: pdcmatch-redis
    spec:
      securityContext:
        runAsNonRoot: true
        runAsUser: 999
        fsGroup: 999
      containers:
        - name: redis
          image: redis:7.2-alpine
          args: ["--appendonly", "yes", "--maxmemory-policy", "noeviction"]
          ports:
            - name: redis
              containerPort: 6379
          readinessProbe:
            exec:
              command: ["redis-cli", "ping"]
            periodSeconds: 5
          resources:
            requests:
              cpu: 250m
              memory: 512Mi
            limits:
              memory: 1Gi
          volumeMounts:
            - name: data
              mountPath: /data
  volumeClaimTemplates:
    - metadata:
        name: data
      spec:
        accessModes: ["ReadWriteOnce"]
        resources:
          requests:
            storage: 4Gi
---
apiVersion: v1
kind: Service
metadata:
  name: pdcmatch-redis
  labels:
    app: pdcmatch-redis
spec:
  selector:
    app: pdcmatch-redis
  ports:
    - name: redis
      port: 6379
      targetPort: redis
