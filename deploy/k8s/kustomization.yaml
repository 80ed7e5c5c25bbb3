# The Kustomize base of recell: `kubectl apply -k deploy/k8s` (after creating
# the API-key Secret, see deploy/README.md). Overlays change the image, the
# replica bounds and the settings; components/ holds optional parts.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
labels:
  - pairs:
      app.kubernetes.io/name: recell
      app.kubernetes.io/part-of: recell
    includeSelectors: true
resources:
  - deployment.yaml
  - service.yaml
  - poddisruptionbudget.yaml
  - horizontalpodautoscaler.yaml
  - networkpolicy.yaml
configMapGenerator:
  - name: recell-settings
    envs:
      - settings.env
images:
  - name: recell
    newTag: 0.1.0
