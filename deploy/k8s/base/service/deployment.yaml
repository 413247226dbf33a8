apiVersion: apps/v1
kind: Deployment
metadata:
  name: hvr-server
  labels: {app.kubernetes.io/name: hvr, app.kubernetes.io/component: server}
spec:
  replicas: 2
  selector:
    matchLabels: {app.kubernetes.io/name: hvr, app.kubernetes.io/component: server}
  template:
    metadata:
      labels: {app.kubernetes.io/name: hvr, app.kubernetes.io/component: server}
      # The HTTP side port's /metrics (Prometheus text format), for annotation-based scraping.
      annotations: {prometheus.io/scrape: "true", prometheus.io/port: "8080", prometheus.io/path: /metrics}
    spec:
      # Longer than the server's --grace (30 s): SIGTERM drains in-flight renders before the kill.
      terminationGracePeriodSeconds: 45
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: hvr-server
          image: hvr:latest
          args:
            - --avatars=/avatars
            - --listen=0.0.0.0:50051
            - --threads-per-render=$(HVR_THREADS)
            - --max-concurrent=1
            - --grace=30
            - --http=0.0.0.0:8080
          env:
            # Threads per render follow the CPU limit (whole cores, rounded up).
            - name: HVR_THREADS
              valueFrom:
                resourceFieldRef: {containerName: hvr-server, resource: limits.cpu, divisor: "1"}
          ports:
            - {name: grpc, containerPort: 50051, protocol: TCP}
            - {name: http, containerPort: 8080, protocol: TCP}
          readinessProbe:
            httpGet: {path: /readyz, port: http}  # 503 as soon as a drain starts
            initialDelaySeconds: 2
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 10
            periodSeconds: 20
            failureThreshold: 3
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: avatars, mountPath: /avatars, readOnly: true}
            - {name: tmp, mountPath: /tmp}
      volumes:
        - name: avatars
          persistentVolumeClaim: {claimName: hvr-avatars, readOnly: true}
        - name: tmp
          emptyDir: {}
