# One session is one WebSocket connection, so no session affinity is needed:
# any pod can take any new session.
apiVersion: v1
kind: Service
metadata:
  name: recell
spec:
  type: ClusterIP
  ports:
    - name: http
      port: 8080
      targetPort: http
      protocol: TCP
