# The daemon under the restricted Pod Security profile: non-root, no capabilities, RuntimeDefault
# seccomp, read-only root filesystem, no privilege escalation (`.ci/check_manifests` holds it to that).
# No `replicas`: the HorizontalPodAutoscaler (hpa.yaml) owns the count.
apiVersion: apps/v1
kind: Deployment
metadata:
  name: cknet
  labels: {app: cknet}
spec:
  selector:
    matchLabels: {app: cknet}
  template:
    metadata:
      labels: {app: cknet}
      annotations:
        prometheus.io/scrape: "true"
        prometheus.io/port: "9090"
        prometheus.io/path: /metrics
    spec:
      # preStop (5 s) + drain (10 s) + margin: the kubelet must not kill a draining pod.
      terminationGracePeriodSeconds: 25
      # Replicas on different nodes (and zones where there are any), so that one node lost is one
      # replica lost.
      topologySpreadConstraints:
        - maxSkew: 1
          topologyKey: kubernetes.io/hostname
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app: cknet}
        - maxSkew: 1
          topologyKey: topology.kubernetes.io/zone
          whenUnsatisfiable: ScheduleAnyway
          labelSelector:
            matchLabels: {app: cknet}
      securityContext:
        runAsNonRoot: true
        runAsUser: 10001
        runAsGroup: 10001
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: cknet
          image: cknet:0.1.0
          imagePullPolicy: IfNotPresent
          # The daemon also closes each client connection after a maximum age (30 min, with the drain
          # timeout as grace), so long-lived clients reconnect and spread over new pods.
          args: ["--workers", "2", "--drain-timeout", "10", "--metrics-addr", "0.0.0.0:9090"]
          ports:
            - {name: grpc, containerPort: 50051}
            - {name: metrics, containerPort: 9090}
          env:
            - {name: RUST_LOG, value: info}
            # With TLS on (--tls-cert/--tls-key from a Secret volume), point the probes at the CA:
            # - {name: CKNET_HEALTH_TLS_CA, value: /etc/cknet/tls/ca.crt}
          lifecycle:
            # Endpoints are removed asynchronously: keep serving a few seconds after the pod is
            # marked terminating, then SIGTERM starts the bounded drain.
            preStop:
              exec: {command: ["sleep", "5"]}
          # Probes through the binary's own grpc.health.v1 client, which speaks TLS when
          # CKNET_HEALTH_TLS_CA is set (the kubelet's native gRPC probe cannot).
          readinessProbe:
            exec: {command: ["cknet", "health", "--addr", "127.0.0.1:50051", "--service", "cknet.v1.Cknet"]}
            periodSeconds: 5
            timeoutSeconds: 4
          livenessProbe:
            exec: {command: ["cknet", "health", "--addr", "127.0.0.1:50051", "--service", ""]}
            initialDelaySeconds: 5
            periodSeconds: 10
            timeoutSeconds: 4
          resources:
            requests: {cpu: "1", memory: 256Mi}
            limits: {cpu: "2", memory: 1Gi}
          securityContext:
            allowPrivilegeEscalation: false
            readOnlyRootFilesystem: true
            runAsNonRoot: true
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
