# A 10-day training run loses up to one checkpoint interval per disruption, so nothing evicts the
# head (the driver) or the train workers voluntarily: these budgets block drains, cluster-autoscaler
# scale-downs and Karpenter consolidation of their nodes (raycluster.yaml also sets
# karpenter.sh/do-not-disrupt on those pods). Involuntary losses (hardware, spot) are retried by
# Ray Train from the last checkpoint (train.max_failures). To drain such a node on purpose, stop the
# RayJob first (the run resumes from storage when it is applied again).
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: marepo-ray-head
  namespace: marepo
spec:
  maxUnavailable: 0
  selector:
    matchLabels: {ray.io/cluster: marepo-ray, ray.io/node-type: head}
---
apiVersion: policy/v1
kind: PodDisruptionBudget
metadata:
  name: marepo-train-workers
  namespace: marepo
spec:
  maxUnavailable: 0
  selector:
    matchLabels: {ray.io/cluster: marepo-ray, ray.io/group: train-workers}
