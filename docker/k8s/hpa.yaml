apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: cknet
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: cknet}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
