# Who may open a connection to whom in the namespace (ingress; egress stays open for S3, DNS and the
# image registry). MLflow has no authentication and the dashboard runs jobs, so both admit only the
# Ray pods (KubeRay labels them ray.io/cluster) and the RayJob's submitter; the KubeRay operator also
# polls the head's Jobs API for the RayJob's status. `kubectl port-forward` goes through the kubelet
# into the pod's own network namespace and is not affected.
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: marepo-ray
  namespace: marepo
spec:
  podSelector:
    matchLabels: {ray.io/cluster: marepo-ray}
  policyTypes: [Ingress]
  ingress:
    - from:   # Ray's own traffic (GCS, raylets, object transfer, NCCL): many ports, all within the cluster
        - podSelector:
            matchLabels: {ray.io/cluster: marepo-ray}
    - from:   # the dashboard / Jobs API
        - podSelector:
            matchLabels: {app.kubernetes.io/component: marepo-submitter}
        - namespaceSelector:
            matchLabels: {kubernetes.io/metadata.name: kuberay-system}
          podSelector:
            matchLabels: {app.kubernetes.io/name: kuberay-operator}
      ports:
        - {protocol: TCP, port: 8265}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: marepo-mlflow
  namespace: marepo
spec:
  podSelector:
    matchLabels: {app: marepo-mlflow}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {ray.io/cluster: marepo-ray}
        - podSelector:
            matchLabels: {app.kubernetes.io/component: marepo-submitter}
      ports:
        - {protocol: TCP, port: 5000}
