# Headless: clients resolve every pod (dns:///hvr-server-headless:50051) and balance per call with
# round_robin; a ClusterIP pins a long-lived HTTP/2 channel to one pod.
apiVersion: v1
kind: Service
metadata:
  name: hvr-server-headless
  labels: {app.kubernetes.io/name: hvr}
spec:
  clusterIP: None
  selector: {app.kubernetes.io/name: hvr, app.kubernetes.io/component: server}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
---
apiVersion: v1
kind: Service
metadata:
  name: hvr-server
  labels: {app.kubernetes.io/name: hvr}
spec:
  type: ClusterIP
  selector: {app.kubernetes.io/name: hvr, app.kubernetes.io/component: server}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc}
