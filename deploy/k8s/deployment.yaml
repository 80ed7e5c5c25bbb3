# One pod = one `recell serve` on one CPU: the figure measured in
# benches/BENCHMARKS.md (24 real-time sessions at 48 kHz input with p99 added
# latency under 33 ms on one core), so RECELL_MAX_SESSIONS caps a pod there and
# the autoscaler adds pods before it is reached.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: recell
spec:
  replicas: 2
  revisionHistoryLimit: 5
  selector:
    matchLabels:
      app.kubernetes.io/name: recell
  strategy:
    type: RollingUpdate
    rollingUpdate:
      maxUnavailable: 0
      maxSurge: 1
  template:
    metadata:
      labels:
        app.kubernetes.io/name: recell
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "8080"
        prometheus.io/path: /metrics
    spec:
      # Above RECELL_GRACE_SECONDS (30) + the preStop pause (5) + the write
      # timeout (5): a draining pod finishes its sessions before it is killed.
      terminationGracePeriodSeconds: 45
      automountServiceAccountToken: false
      enableServiceLinks: false
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile:
          type: RuntimeDefault
      containers:
        - name: recell
          image: recell
          imagePullPolicy: IfNotPresent
          args: ["serve"]
          ports:
            - name: http
              containerPort: 8080
              protocol: TCP
          envFrom:
            - configMapRef:
                name: recell-settings
          env:
            - name: RECELL_API_KEYS
              valueFrom:
                secretKeyRef:
                  name: recell-api-keys
                  key: keys
            # One inference thread per CPU of the limit.
            - name: RECELL_ENGINE_THREADS
              valueFrom:
                resourceFieldRef:
                  containerName: recell
                  resource: limits.cpu
                  divisor: "1"
          resources:
            # Measured: 96 MB resident idle, 146 MB with 48 sessions.
            requests:
              cpu: "1"
              memory: 256Mi
            limits:
              cpu: "1"
              memory: 512Mi
          # The listener opens once the model is loaded and planned.
          startupProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 2
            failureThreshold: 60
          livenessProbe:
            httpGet:
              path: /healthz
              port: http
            periodSeconds: 10
            timeoutSeconds: 3
            failureThreshold: 3
          # 503 while draining or full: no new sessions are sent to this pod.
          readinessProbe:
            httpGet:
              path: /readyz
              port: http
            periodSeconds: 2
            timeoutSeconds: 2
            failureThreshold: 1
          lifecycle:
            # Lets the endpoints drop this pod before SIGTERM closes its listener.
            preStop:
              sleep:
                seconds: 5
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            privileged: false
            capabilities:
              drop: ["ALL"]
