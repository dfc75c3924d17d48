# Scales on load, not CPU alone: the calls in flight per pod (cknet_in_flight_requests, summed over
# methods, Control streams included) through a custom-metrics adapter such as prometheus-adapter,
# with a rule like
#   seriesQuery: 'cknet_in_flight_requests{namespace!="",pod!=""}'
#   name: {as: cknet_calls_in_flight}
#   metricsQuery: 'sum(<<.Series>>{<<.LabelMatchers>>}) by (<<.GroupBy>>)'
# The target below: 8 calls in flight per pod (2 compute threads, 4 calls waiting for each); tune it
# to the queue wait you accept (cknet_queue_seconds). CPU stays as the second signal.
apiVersion: autoscaling/v2
kind: HorizontalPodAutoscaler
metadata:
  name: cknet
spec:
  scaleTargetRef: {apiVersion: apps/v1, kind: Deployment, name: cknet}
  minReplicas: 2
  maxReplicas: 10
  metrics:
    - type: Pods
      pods:
        metric: {name: cknet_calls_in_flight}
        target: {type: AverageValue, averageValue: "8"}
    - type: Resource
      resource:
        name: cpu
        target: {type: Utilization, averageUtilization: 70}
  behavior:
    # A scale-down drains pods (their Control streams resume elsewhere): not on every dip.
    scaleDown:
      stabilizationWindowSeconds: 300
