# A statically provisioned EFS volume: EFS offers ReadWriteMany (EBS offers only ReadWriteOnce, and no
# CSI driver on AWS provisions ReadOnlyMany), so every Ray pod can mount it at once; they mount it
# read-only (mount-dataset.yaml), the fill Job read-write. Replace the file system and access point ids.
apiVersion: storage.k8s.io/v1
kind: StorageClass
metadata:
  name: marepo-efs
provisioner: efs.csi.aws.com
reclaimPolicy: Retain
---
apiVersion: v1
kind: PersistentVolume
metadata:
  name: marepo-dataset
spec:
  capacity: {storage: 1Ti}   # EFS is elastic; Kubernetes requires a figure
  volumeMode: Filesystem
  accessModes: [ReadWriteMany]
  persistentVolumeReclaimPolicy: Retain
  storageClassName: marepo-efs
  csi:
    driver: efs.csi.aws.com
    volumeHandle: "fs-0REPLACE_WITH_EFS_ID::fsap-0REPLACE_WITH_ACCESS_POINT_ID"
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: marepo-dataset
  namespace: marepo
spec:
  accessModes: [ReadWriteMany]
  storageClassName: marepo-efs
  volumeName: marepo-dataset
  resources:
    requests: {storage: 1Ti}
