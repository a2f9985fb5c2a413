# Scales on whichever asks for more replicas: CPU, or the per-pod pdcmatch_queue_depth gauge
# (matches, jobs and uploads waiting for a worker). CPU sits at its limit as soon as every
# worker is busy, so it cannot tell a busy pod from one with a backlog; the queue can. A pod's
# queue holds PDCMATCH_QUEUE_SIZE (16) before it answers 503, so a target of 2 waiting per pod
# adds replicas well before clients see overload. The Pods metric needs prometheus-adapter with
# the rule in prometheus-adapter-rules.yaml. Without it the HPA can still scale up on CPU, but
# skips scaling down while a metric is unavailable (Kubernetes' rule for multiple metrics).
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
    - type: Pods
      pods:
        metric:
          name: pdcmatch_queue_depth
        target:
          type: AverageValue
          averageValue: "2"
