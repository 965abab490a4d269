# KubeRay RayJob: runs the paper-scale pipeline on the RayCluster of raycluster.yaml (selected by
# name), storage on the object store, tracking on the in-cluster MLflow server (mlflow.yaml).
# KubeRay pastes the entrypoint unquoted after `ray job submit ... --` into the submitter's shell
# command, so it is one plain command (no `cd`, `&&`, `$` or other shell syntax): the image has the
# package installed and the preset name `configs/mapfree-paper.yaml` resolves from any directory. The
# driver joins this cluster through the RAY_ADDRESS that Ray Jobs set. No backoffLimit: on a shared
# cluster (clusterSelector) KubeRay >= 1.6 rejects it; rerunning (delete + apply) resumes the run,
# every stage skips what is on storage. Its inputs are where docs/cluster.md uploads them: the dataset
# and the evaluation datasets where the preset reads them (s3://marepo/datasets/), the released encoder
# (not in the image) at s3://marepo/weights/, each fetched once into the node's dataset cache
# (tests/test_infra_inputs.py runs the preflight of this very command on objects laid out that way).
#   kubectl apply -k infra/k8s && kubectl -n marepo logs -f job/marepo-mapfree-paper
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: marepo-mapfree-paper
  namespace: marepo
spec:
  clusterSelector:
    ray.io/cluster: marepo-ray
  entrypoint: >-
    marepo run configs/mapfree-paper.yaml
    --storage s3://marepo/runs
    --mlflow-uri http://marepo-mlflow.marepo.svc.cluster.local:5000
    --set encoder.path=s3://marepo/weights/ace_encoder_pretrained.pt
  submissionMode: K8sJobMode
  shutdownAfterJobFinishes: false   # the cluster is shared; it scales its GPU workers to zero when idle
  submitterPodTemplate:
    metadata:
      labels:
        app.kubernetes.io/component: marepo-submitter   # network-policies.yaml admits it to the head
    spec:
      serviceAccountName: marepo-submitter
      automountServiceAccountToken: false
      restartPolicy: Never
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 100
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: ray-job-submitter
          image: ghcr.io/marepo-scale/marepo-cpu:0.1.0   # submits over HTTP: no GPU, no CUDA build
          securityContext:
            runAsNonRoot: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
          resources:
            requests: {cpu: "500m", memory: 1Gi}
            limits: {cpu: "1", memory: 2Gi}
