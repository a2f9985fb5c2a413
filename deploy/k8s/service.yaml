apiVersion: v1
kind: Service
metadata:
  name: pdcmatch
  labels:
    app: pdcmatch
spec:
  selector:
    app: pdcmatch
  ports:
    - name: http
      port: 80
      targetPort: http
