# Headless: clients resolve every pod and balance per request (gRPC pins one HTTP/2 connection to one
# pod, so a plain ClusterIP would send all of a client's calls to a single replica): in Python
# cknet.channel("dns:///cknet.NAMESPACE.svc.cluster.local:50051") (round_robin and the retry policy),
# in Rust `cknet control --server dns:///cknet.NAMESPACE.svc.cluster.local:50051`. Or put the nginx
# of docker/nginx/cknet.conf in front and point clients at it.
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
