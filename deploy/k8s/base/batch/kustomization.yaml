apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - job.yaml
configMapGenerator:
  - name: hvr-batch-job
    files: [job.json, poses.jsonl]
replacements:
  # JOB_COMPLETION_COUNT always equals spec.completions (after this overlay's patches).
  - source: {kind: Job, name: hvr-batch, fieldPath: spec.completions}
    targets:
      - select: {kind: Job, name: hvr-batch}
        fieldPaths: ["spec.template.spec.containers.[name=hvr-batch].env.[name=JOB_COMPLETION_COUNT].value"]
        options: {create: false}
