# The base behind ingress-nginx: WebSocket upgrades pass through, and the proxy
# timeouts outlast a session (RECELL_MAX_SESSION_SECONDS, default 3600 s), so
# the proxy never cuts a live stream. Set the host (and TLS) for your cluster.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../k8s
  - ingress.yaml
components:
  - ../../components/servicemonitor
