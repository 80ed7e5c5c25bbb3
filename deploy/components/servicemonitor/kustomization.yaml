# Optional: a Prometheus Operator ServiceMonitor for /metrics. Add it to an
# overlay with `components: [../../components/servicemonitor]` (deploy/overlays/ingress-nginx does).
apiVersion: kustomize.config.k8s.io/v1alpha1
kind: Component
resources:
  - servicemonitor.yaml
