# A small cluster: 2-core pods, 1-4 server replicas, a 2-shard batch job.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
namespace: hvr-small
resources:
  - ../../base/service
  - ../../base/batch
images:
  - {name: hvr, newName: registry.example.com/hvr, newTag: "0.1.0"}
patches:
  - target: {kind: HorizontalPodAutoscaler, name: hvr-server}
    patch: |-
      - {op: replace, path: /spec/minReplicas, value: 1}
      - {op: replace, path: /spec/maxReplicas, value: 4}
  - target: {kind: PodDisruptionBudget, name: hvr-server}
    patch: |-
      - {op: replace, path: /spec/minAvailable, value: 0}
  - target: {kind: Job, name: hvr-batch}
    patch: |-
      - {op: replace, path: /spec/completions, value: 2}
      - {op: replace, path: /spec/parallelism, value: 2}
replacements:
  # JOB_COMPLETION_COUNT always equals spec.completions (after this overlay's patches).
  - source: {kind: Job, name: hvr-batch, fieldPath: spec.completions}
    targets:
      - select: {kind: Job, name: hvr-batch}
        fieldPaths: ["spec.template.spec.containers.[name=hvr-batch].env.[name=JOB_COMPLETION_COUNT].value"]
        options: {create: false}
