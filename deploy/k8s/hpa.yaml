# Scales on CPU (always available). With a Prometheus adapter, scale on the
# pdcmatch_queue_depth gauge instead (a Pods metric, target averageValue ~2).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: pdcmatch
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: pdcmatch
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
