# Optional: the dataset on a pre-provisioned EFS file system (ReadWriteMany) instead of the bucket.
# The Ray pods mount it read-only at /data and the run reads /data/mapfree/train; one Job
# (marepo-dataset-fill) mounts it read-write and copies the dataset in from the bucket. The default
# (infra/k8s alone) reads the dataset from s3://marepo/datasets/ and needs no volume.
# Before applying: an EFS file system in the cluster's VPC with a mount target per subnet, the EFS CSI
# driver, and an access point owned by uid 1000 / gid 100 (the image's `ray` user) whose ids replace
# the volumeHandle in volume.yaml. Then:
#   kubectl apply -k infra/overlays/dataset-volume
#   kubectl -n marepo wait --for=condition=complete job/marepo-dataset-fill --timeout=24h
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../k8s
  - volume.yaml
  - fill-job.yaml
images:
  - name: amazon/aws-cli
    newTag: "2.27.0"
patches:
  - target: {group: ray.io, version: v1, kind: RayCluster, name: marepo-ray}
    path: mount-dataset.yaml
  - target: {group: ray.io, version: v1, kind: RayJob, name: marepo-mapfree-paper}
    patch: |-
      - op: replace
        path: /spec/entrypoint
        value: >-
          marepo run configs/mapfree-paper.yaml
          --storage s3://marepo/runs
          --mlflow-uri http://marepo-mlflow.marepo.svc.cluster.local:5000
          --set run.dataset=/data/mapfree/train
