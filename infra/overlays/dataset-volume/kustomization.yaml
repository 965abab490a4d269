# Optional: the dataset on a pre-provisioned EFS file system (ReadWriteMany) instead of the bucket.
# The Ray pods mount it read-only at /data and the run reads /data/mapfree/train and the evaluation
# datasets at /data/ace; one Job (marepo-dataset-fill) mounts it read-write and copies them in from the
# bucket. The RayJob's submitter waits (an init container) for the marker that Job writes last, so the
# run starts only after the copy has completed. The encoder is still read from the bucket. The
# default (infra/k8s alone) reads everything from s3://marepo/ and needs no volume.
# Before applying: an EFS file system in the cluster's VPC with a mount target per subnet, the EFS CSI
# driver, and an access point owned by uid 1000 / gid 100 (the image's `ray` user) whose ids replace
# the volumeHandle in volume.yaml. Then:
#   kubectl apply -k infra/overlays/dataset-volume
#   kubectl -n marepo wait --for=condition=complete job/marepo-dataset-fill --timeout=24h   # to watch it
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
          --set encoder.path=s3://marepo/weights/ace_encoder_pretrained.pt
          --set run.dataset=/data/mapfree/train
          --set run.eval_datasets.0.path=/data/ace
          --set run.eval_datasets.1.path=/data/ace
  - target: {group: ray.io, version: v1, kind: RayJob, name: marepo-mapfree-paper}
    path: wait-for-fill.yaml
replacements:   # the init container runs the submitter's own image, as infra/k8s/kustomization.yaml pins it
  - source: {kind: RayJob, name: marepo-mapfree-paper, fieldPath: spec.submitterPodTemplate.spec.containers.0.image}
    targets:
      - select: {kind: RayJob, name: marepo-mapfree-paper}
        fieldPaths: [spec.submitterPodTemplate.spec.initContainers.0.image]
