# The avatars (*.avatar.safetensors), mounted read-only by every server pod.
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: hvr-avatars
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests: {storage: 10Gi}
