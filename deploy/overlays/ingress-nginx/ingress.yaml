apiVersion: networking.k8s.io/v1
kind: Ingress
metadata:
  name: recell
  annotations:
    nginx.ingress.kubernetes.io/proxy-read-timeout: "3700"
    nginx.ingress.kubernetes.io/proxy-send-timeout: "3700"
    nginx.ingress.kubernetes.io/proxy-body-size: "2m"
spec:
  ingressClassName: nginx
  rules:
    - host: recell.example.com
      http:
        paths:
          - path: /
            pathType: Prefix
            backend:
              service:
                name: recell
                port:
                  name: http
