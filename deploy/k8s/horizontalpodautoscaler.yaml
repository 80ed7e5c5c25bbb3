# Scales on live sessions per pod (`recell_sessions_active`, served to the
# custom metrics API by the Prometheus adapter: deploy/README.md), with CPU as
# the fallback that still scales up when the custom metric is unavailable. The
# target, 16 sessions, is two thirds of what one pod holds (24), leaving room
# for the sessions that arrive while a new pod starts (about 10 s).
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: recell
spec:
  scaleTargetRef:
    apiVersion: apps/v1
    kind: Deployment
    name: recell
  minReplicas: 2
  maxReplicas: 20
  metrics:
    - type: Pods
      pods:
        metric:
          name: recell_sessions_active
        target:
          type: AverageValue
          averageValue: "16"
    - type: Resource
      resource:
        name: cpu
        target:
          type: Utilization
          averageUtilization: 70
  behavior:
    scaleUp:
      stabilizationWindowSeconds: 0
      policies:
        - type: Pods
          value: 4
          periodSeconds: 30
    # Removing a pod drains its sessions: do it slowly, one at a time.
    scaleDown:
      stabilizationWindowSeconds: 600
      policies:
        - type: Pods
          value: 1
          periodSeconds: 120
