apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: pdcmatch
spec:
  minAvailable: 1
  selector:
    matchLabels:
      app: pdcmatch
