apiVersion: monitoring.coreos.com/v1
kind: ServiceMonitor
metadata:
  name: recell
spec:
  selector:
    matchLabels:
      app.kubernetes.io/name: recell
  endpoints:
    - port: http
      path: /metrics
      interval: 15s
