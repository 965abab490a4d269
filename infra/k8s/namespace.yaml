# Namespace, the pods' service account (bound to a cloud IAM role: no keys in files) and the
# read-only dataset volume (the Map-free training scenes, mounted at /data in every Ray pod).
apiVersion: v1
kind: Namespace
metadata:
  name: marepo
---
apiVersion: v1
kind: ServiceAccount
metadata:
  name: marepo-ray
  namespace: marepo
  annotations:
    # EKS IRSA: the role grants s3:GetObject/PutObject/ListBucket on the marepo bucket only.
    # Replace ACCOUNT_ID; on GKE use iam.gke.io/gcp-service-account instead.
    eks.amazonaws.com/role-arn: arn:aws:iam::ACCOUNT_ID:role/marepo-ray-s3
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: marepo-dataset
  namespace: marepo
spec:
  accessModes: [ReadOnlyMany]
  resources:
    requests:
      storage: 250Gi
