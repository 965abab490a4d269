# The one writer of the dataset volume: copies s3://marepo/datasets/ (uploaded with
# `marepo datasets upload`: mapfree/ and ace/, docs/cluster.md) to it, so the volume holds
# /data/mapfree/train/... and /data/ace/7scenes_*/..., where the RayJob reads them. `aws s3 sync`
# copies only what is missing or changed, so a retry or a rerun resumes; nothing else mounts the volume
# read-write. The marker /data/.marepo-filled is removed first and written last: the RayJob's submitter
# (kustomization.yaml) waits for it, so the run starts only once the copy is complete. Hidden names are
# no scenes to the pipeline. To fill again (new data on the bucket), delete this Job and apply again.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: marepo-dataset-fill
  namespace: marepo
  annotations:
    # s3:GetObject/ListBucket on s3://marepo/datasets/ only. Replace ACCOUNT_ID.
    eks.amazonaws.com/role-arn: arn:aws:iam::ACCOUNT_ID:role/marepo-dataset-read
automountServiceAccountToken: false
---
apiVersion: batch/v1
kind: Job
metadata:
  name: marepo-dataset-fill
  namespace: marepo
spec:
  backoffLimit: 3
  template:
    spec:
      serviceAccountName: marepo-dataset-fill
      restartPolicy: OnFailure
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 100
        fsGroup: 100
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: fill
          image: amazon/aws-cli
          command: ["sh", "-c"]
          args:
            - rm -f /data/.marepo-filled && aws s3 sync --only-show-errors s3://marepo/datasets/ /data/ && touch /data/.marepo-filled
          env:
            - {name: AWS_DEFAULT_REGION, value: us-east-1}
            - {name: HOME, value: /tmp}   # the CLI's cache; the image has no home for uid 1000
          securityContext:
            runAsNonRoot: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
          resources:
            requests: {cpu: "2", memory: 4Gi}
            limits: {cpu: "2", memory: 4Gi}
          volumeMounts:
            - {name: dataset, mountPath: /data}
      volumes:
        - name: dataset
          persistentVolumeClaim: {claimName: marepo-dataset}
