# A large cluster: 8-core pods (8 threads per render), 4-32 server replicas, a 32-shard batch job, TLS.
# TLS: the Secret hvr-server-tls (type kubernetes.io/tls, with ca.crt, e.g. from cert-manager) is
# mounted at /etc/hvr/tls in the servers and the batch pods; kubelet's gRPC probes cannot speak TLS, so
# they use the server's plaintext health-only port 50052.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: hvr-large
resources:
  - ../../base/service
  - ../../base/batch
images:
  - {name: hvr, newName: registry.example.com/hvr, newTag: "0.1.0"}
patches:
  - target: {kind: Deployment, name: hvr-server}
    patch: |-
      - {op: replace, path: /spec/template/spec/containers/0/resources, value: {requests: {cpu: "8", memory: 8Gi}, limits: {cpu: "8", memory: 12Gi}}}
      - {op: add, path: /spec/template/spec/containers/0/args/-, value: --tls-cert=/etc/hvr/tls/tls.crt}
      - {op: add, path: /spec/template/spec/containers/0/args/-, value: --tls-key=/etc/hvr/tls/tls.key}
      - {op: add, path: /spec/template/spec/containers/0/args/-, value: "--health-listen=0.0.0.0:50052"}
      - {op: add, path: /spec/template/spec/containers/0/ports/-, value: {name: health, containerPort: 50052, protocol: TCP}}
      - {op: replace, path: /spec/template/spec/containers/0/livenessProbe/grpc/port, value: 50052}
      - {op: add, path: /spec/template/spec/containers/0/volumeMounts/-, value: {name: tls, mountPath: /etc/hvr/tls, readOnly: true}}
      - {op: add, path: /spec/template/spec/volumes/-, value: {name: tls, secret: {secretName: hvr-server-tls, defaultMode: 0440}}}
  - target: {kind: HorizontalPodAutoscaler, name: hvr-server}
    patch: |-
      - {op: replace, path: /spec/minReplicas, value: 4}
      - {op: replace, path: /spec/maxReplicas, value: 32}
  - target: {kind: PodDisruptionBudget, name: hvr-server}
    patch: |-
      - {op: replace, path: /spec/minAvailable, value: 2}
  - target: {kind: Job, name: hvr-batch}
    patch: |-
      - {op: replace, path: /spec/completions, value: 32}
      - {op: replace, path: /spec/parallelism, value: 16}
      - {op: replace, path: /spec/template/spec/containers/0/resources, value: {requests: {cpu: "8", memory: 8Gi}, limits: {cpu: "8", memory: 12Gi}}}
      - {op: add, path: /spec/template/spec/containers/0/env/-, value: {name: HVR_TLS_CA, value: /etc/hvr/tls/ca.crt}}
      - {op: add, path: /spec/template/spec/containers/0/volumeMounts/-, value: {name: tls, mountPath: /etc/hvr/tls, readOnly: true}}
      - {op: add, path: /spec/template/spec/volumes/-, value: {name: tls, secret: {secretName: hvr-server-tls, items: [{key: ca.crt, path: ca.crt}]}}}
replacements:
  # JOB_COMPLETION_COUNT always equals spec.completions (after this overlay's patches).
  - source: {kind: Job, name: hvr-batch, fieldPath: spec.completions}
    targets:
      - select: {kind: Job, name: hvr-batch}
        fieldPaths: ["spec.template.spec.containers.[name=hvr-batch].env.[name=JOB_COMPLETION_COUNT].value"]
        options: {create: false}
