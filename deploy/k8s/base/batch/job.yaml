# A sharded batch render: pod i renders shard JOB_COMPLETION_INDEX of JOB_COMPLETION_COUNT of the job
# (hvr batch reads both variables), against the service (client-side round-robin over the headless
# Service) or locally; all pods write frames and their manifests to the shared output volume.
apiVersion: batch/v1
kind: Job
metadata:
  name: hvr-batch
  labels: {app.kubernetes.io/name: hvr, app.kubernetes.io/component: batch}
spec:
  completionMode: Indexed
  completions: 4
  parallelism: 4
  backoffLimitPerIndex: 3      # retries per shard; a retried shard resumes from its manifest
  maxFailedIndexes: 1
  template:
    metadata:
      labels: {app.kubernetes.io/name: hvr, app.kubernetes.io/component: batch}
    spec:
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        fsGroup: 10001
      containers:
        - name: hvr-batch
          image: hvr:latest
          command: ["/usr/local/bin/hvr", "batch", "/job/job.json", "--quiet"]
          env:
            # JOB_COMPLETION_INDEX is set by Kubernetes for Indexed Jobs; the count is kept equal to
            # spec.completions by the kustomize replacement below (and by the overlays).
            - name: JOB_COMPLETION_COUNT
              value: "4"
          resources:
            requests: {cpu: "2", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
          securityContext:
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
          volumeMounts:
            - {name: job, mountPath: /job, readOnly: true}
            - {name: output, mountPath: /output}
      volumes:
        - name: job
          configMap: {name: hvr-batch-job}
        - name: output
          persistentVolumeClaim: {claimName: hvr-batch-output}
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: hvr-batch-output
spec:
  accessModes: [ReadWriteMany]
  resources:
    requests: {storage: 50Gi}
