# Voluntary disruptions (node drains, cluster upgrades) take one replica at a time, so the others
# carry the load and the Control streams of the drained one resume on them.
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: cknet
spec:
  maxUnavailable: 1
  selector:
    matchLabels: {app: cknet}
