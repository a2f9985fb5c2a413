apiVersion: apps/v1
kind: Deployment
metadata:
  name: pdcmatch
  labels:
    app: pdcmatch
spec:
  replicas: 2
  selector:
    matchLabels:
      app: pdcmatch
  template:
    metadata:
      labels:
        app: pdcmatch
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/path: /metrics
        prometheus.io/port: "8080"
    spec:
      # Longer than PDCMATCH_DRAIN_TIMEOUT_S so in-flight work drains before SIGKILL.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: pdcmatch
          image: pdcmatch:latest
          args: ["--bind", "0.0.0.0:8080"]
          ports:
            - name: http
              containerPort: 8080
          env:
            - name: PDCMATCH_WORKERS
              value: "2"
            - name: PDCMATCH_QUEUE_SIZE
              value: "16"
            - name: PDCMATCH_DRAIN_TIMEOUT_S
              value: "30"
            - name: PDCMATCH_CACHE_BYTES
              value: "1073741824"
            # Jobs, uploads and Idempotency-Keys shared by every replica (README "Several
            # replicas"): the Secret `pdcmatch-redis` holds `url: redis://[:password@]host:6379/0`
            # (redis.yaml runs one in the cluster, or use a managed Redis). Without it
            # (optional) each replica keeps its own state in memory.
            - name: PDCMATCH_REDIS_URL
              valueFrom:
                secretKeyRef:
                  name: pdcmatch-redis
                  key: url
                  optional: true
            # API keys and tenants, from the Secret `pdcmatch-api-keys` (api-keys-secret.yaml).
            - name: PDCMATCH_API_KEYS_FILE
              value: /etc/pdcmatch/keys/api-keys
          resources:
            requests:
              cpu: "2"
              memory: 2Gi
            limits:
              cpu: "2"
              memory: 4Gi
          startupProbe:
            httpGet:
              path: /health/ready
              port: http
            periodSeconds: 2
            failureThreshold: 60
          readinessProbe:
            httpGet:
              path: /health/ready
              port: http
            periodSeconds: 5
            failureThreshold: 2
          livenessProbe:
            httpGet:
              path: /health/live
              port: http
            periodSeconds: 10
            failureThreshold: 3
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
          volumeMounts:
            - name: cache
              mountPath: /var/lib/pdcmatch/cache
            - name: api-keys
              mountPath: /etc/pdcmatch/keys
              readOnly: true
      volumes:
        - name: cache
          emptyDir:
            sizeLimit: 4Gi
        - name: api-keys
          secret:
            secretName: pdcmatch-api-keys
