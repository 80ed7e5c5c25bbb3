# Voluntary disruptions (node drains, upgrades) take one pod at a time; its
# sessions drain (`going_away`) and clients reconnect to the others.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: recell
spec:
  maxUnavailable: 1
  selector:
    matchLabels:
      app.kubernetes.io/name: recell
