# A large cluster: 8-core pods (8 threads per render), 4-32 server replicas, a 32-shard batch job.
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
replacements:
  # JOB_COMPLETION_COUNT always equals spec.completions (after this overlay's patches).
  - source: {kind: Job, name: hvr-batch, fieldPath: spec.completions}
    targets:
      - select: {kind: Job, name: hvr-batch}
        fieldPaths: ["spec.template.spec.containers.[name=hvr-batch].env.[name=JOB_COMPLETION_COUNT].value"]
        options: {create: false}
