apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: hvr-server
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: hvr-server}
  minReplicas: 2
  maxReplicas: 8
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: hvr-server
spec:
  minAvailable: 1
  selector:
    matchLabels: {app.kubernetes.io/name: hvr, app.kubernetes.io/component: server}
