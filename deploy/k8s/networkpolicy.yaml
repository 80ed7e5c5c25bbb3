# The pods take connections on their one port and open none: recell needs no
# network of its own (no DNS, no downloads).
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: recell
spec:
  podSelector:
    matchLabels:
      app.kubernetes.io/name: recell
  policyTypes:
    - Ingress
    - Egress
  ingress:
    - ports:
        - port: http
          protocol: TCP
  egress: []
