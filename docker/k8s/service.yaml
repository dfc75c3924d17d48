# Headless: clients resolve every pod and balance per request (gRPC pins one HTTP/2 connection to one
# pod, so a plain ClusterIP would send all of a client's calls to a single replica).
apiVersion: v1
kind: Service
metadata:
  name: cknet
spec:
  clusterIP: None
  selector: {app: cknet}
  ports:
    - {name: grpc, port: 50051, targetPort: grpc, appProtocol: grpc}
    - {name: metrics, port: 9090, targetPort: metrics}
