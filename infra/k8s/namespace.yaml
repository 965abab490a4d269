# Namespace and one service account per role, each bound (EKS IRSA; GKE Workload Identity: the
# iam.gke.io/gcp-service-account annotation) to a cloud role that grants only what that role needs;
# no keys in any file. Replace ACCOUNT_ID. The dataset is read from the bucket by default
# (run.dataset: s3://...); overlays/dataset-volume adds an EFS volume instead.
# Pod Security Admission warns about and audits any pod that breaks the `restricted` profile (every
# pod here meets it: non-root, no privilege escalation, capabilities dropped, seccomp RuntimeDefault);
# switch `warn` to `enforce` once the KubeRay version in use is checked to inject compliant containers.
# Images from a private registry: every pod that pulls the project's image runs under one of the three
# service accounts below, and a service account's imagePullSecrets reach all its pods (KubeRay's
# autoscaler sidecar and Redis cleanup Job included); uncomment the line in each.
apiVersion: v1
kind: Namespace
metadata:
  name: marepo
  labels:
    pod-security.kubernetes.io/warn: restricted
    pod-security.kubernetes.io/audit: restricted
---
# Ray head and workers: s3:GetObject/PutObject/DeleteObject/ListBucket on the marepo bucket.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: marepo-ray
  namespace: marepo
  annotations:
    eks.amazonaws.com/role-arn: arn:aws:iam::ACCOUNT_ID:role/marepo-ray-s3
# Private registry: create the pull secret (kubectl -n marepo create secret docker-registry
# marepo-registry --docker-server=... --docker-username=... --docker-password=...) and uncomment:
# imagePullSecrets: [{name: marepo-registry}]
---
# The RayJob's submitter pod: talks to the head's Jobs API only; no cloud role, no Kubernetes API token.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: marepo-submitter
  namespace: marepo
automountServiceAccountToken: false
# Private registry: create the pull secret (kubectl -n marepo create secret docker-registry
# marepo-registry --docker-server=... --docker-username=... --docker-password=...) and uncomment:
# imagePullSecrets: [{name: marepo-registry}]
---
# The MLflow server: its artifact prefix s3://marepo/mlflow only.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: marepo-mlflow
  namespace: marepo
  annotations:
    eks.amazonaws.com/role-arn: arn:aws:iam::ACCOUNT_ID:role/marepo-mlflow-s3
automountServiceAccountToken: false
# Private registry: create the pull secret (kubectl -n marepo create secret docker-registry
# marepo-registry --docker-server=... --docker-username=... --docker-password=...) and uncomment:
# imagePullSecrets: [{name: marepo-registry}]
