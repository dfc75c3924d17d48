apiVersion: apps/v1
kind: Deployment
metadata:
  name: cknet
  labels: {app: cknet}
spec:
  replicas: 2
  selector:
    matchLabels: {app: cknet}
  template:
    metadata:
      labels: {app: cknet}
    spec:
      terminationGracePeriodSeconds: 20
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
      containers:
        - name: cknet
          image: cknet:latest
          args: ["--workers", "2", "--drain-timeout", "10"]
          ports:
            - {name: grpc, containerPort: 50051}
          env:
            - {name: RUST_LOG, value: info}
          # Native gRPC probes against grpc.health.v1 (Kubernetes >= 1.24).
          readinessProbe:
            grpc: {port: 50051, service: cknet.v1.Cknet}
            periodSeconds: 5
          livenessProbe:
            grpc: {port: 50051}
            initialDelaySeconds: 5
            periodSeconds: 10
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "2", memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
