# KubeRay RayCluster for the paper-scale run: a head (runs the pipeline driver, the dashboard, and the
# driver-side stages finetune/evaluate on its GPU; no Ray tasks: num-cpus/num-gpus 0) and two autoscaled
# worker groups whose resources fit every request of the mapfree-paper preset (tests/test_infra.py):
#   map-workers    1 GPU (A10G 24 GB), 7 CPUs, spot: one ACE head (map: 4 CPU, 1 GPU) or two generate
#                  units (3 CPU, 0.5 GPU)
#   train-workers  8 GPUs (A100 40 GB), 90 CPUs, on demand: the 8 Ray Train workers (7 CPU, 1 GPU each),
#                  DDP over NCCL
# Every GPU type here is one the image's torch build has kernels for (infra/gpu-support.yaml,
# infra/README.md "CUDA build and GPU types"). Requires KubeRay >= 1.5.1 (token auth) and the NVIDIA
# device plugin. Apply with `kubectl apply -k infra/k8s` (kustomization.yaml sets the images).
# Object-store access: the Ray pods' service account is bound to an IAM role (EKS IRSA / GKE Workload
# Identity); no keys in any file. The dashboard and GCS are reachable only inside the cluster
# (ClusterIP, network-policies.yaml); `kubectl -n marepo port-forward svc/marepo-ray-head-svc 8265:8265`.
# The head and the train group run on on-demand capacity and are never disrupted voluntarily
# (disruption.yaml, karpenter.sh/do-not-disrupt); overlays/gcs-ft makes the head restartable.
# Object store: set explicitly per group (object-store-memory, bytes) and /dev/shm sized above it, so
# plasma is in shared memory, never on /tmp (tests/test_infra.py checks the numbers).
# Local disk: nothing is written into the container's layer. Each pod has two disk emptyDirs with a
# sizeLimit: the dataset cache (MAREPO_DATASET_CACHE, at least run.dataset_cache_gb: the training data
# and the evaluation datasets fetched from the bucket) and /tmp/ray (Ray's session: logs and spilled
# objects; named ray-logs, the volume KubeRay shares with its autoscaler sidecar), and requests the
# ephemeral-storage they and the logs need, so the scheduler places it on a node whose disk holds
# them and kubelet's DiskPressure eviction (which a PodDisruptionBudget does not stop) never comes.
# Node groups need root volumes of at least 150 GiB (head, map) and 300 GiB (train), docs/cluster.md.
# Private registry: uncomment imagePullSecrets on the service accounts in namespace.yaml.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: marepo-ray
  namespace: marepo
  labels:
    app.kubernetes.io/part-of: marepo-scale
spec:
  rayVersion: "2.61.0"
  enableInTreeAutoscaling: true
  authOptions:
    mode: token   # KubeRay creates the token Secret and sets RAY_AUTH_TOKEN in every Ray container
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 300
    securityContext: &container-security
      runAsNonRoot: true
      allowPrivilegeEscalation: false
      capabilities: {drop: [ALL]}
      seccompProfile: {type: RuntimeDefault}
  headGroupSpec:
    serviceType: ClusterIP
    rayStartParams:
      num-cpus: "0"             # no Ray tasks on the head: it only drives
      num-gpus: "0"             # its GPU is for the driver's own stages (finetune, evaluate)
      dashboard-host: "0.0.0.0" # inside the pod; the Service is ClusterIP, never public
      object-store-memory: "2000000000"   # 2 GB: the driver's own objects; /dev/shm below is 3 GiB
    template:
      metadata:
        annotations:
          karpenter.sh/do-not-disrupt: "true"   # the driver of a 10-day run
      spec:
        serviceAccountName: marepo-ray
        securityContext: &pod-security
          runAsNonRoot: true
          runAsUser: 1000   # the image's `ray` user
          runAsGroup: 100
          fsGroup: 100
          seccompProfile: {type: RuntimeDefault}
        nodeSelector: {node.kubernetes.io/instance-type: g4dn.2xlarge}   # 8 vCPU, 32 GiB, 1x T4 16 GB
        affinity: &on-demand
          nodeAffinity:
            requiredDuringSchedulingIgnoredDuringExecution:
              nodeSelectorTerms:   # either term: Karpenter node pools or EKS managed node groups
                - matchExpressions: [{key: karpenter.sh/capacity-type, operator: In, values: [on-demand]}]
                - matchExpressions: [{key: eks.amazonaws.com/capacityType, operator: In, values: [ON_DEMAND]}]
        tolerations:
          - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
        containers:
          - name: ray-head
            image: ghcr.io/marepo-scale/marepo-cuda:0.1.0
            securityContext: *container-security
            resources:
              requests: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1", ephemeral-storage: 100Gi}
              limits: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1", ephemeral-storage: 100Gi}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
            env: &marepo-env
              - {name: AWS_DEFAULT_REGION, value: us-east-1}
              - {name: MLFLOW_TRACKING_URI, value: "http://marepo-mlflow.marepo.svc.cluster.local:5000"}
              - {name: MLFLOW_DISABLE_TELEMETRY, value: "true"}
              - {name: RAY_USAGE_STATS_ENABLED, value: "0"}
              - {name: MAREPO_DATASET_CACHE, value: /cache/datasets}   # on the dataset-cache volume
            volumeMounts:
              - {name: dshm, mountPath: /dev/shm}
              - {name: dataset-cache, mountPath: /cache}
              - {name: ray-logs, mountPath: /tmp/ray}
        volumes:
          - name: dshm   # Ray's object store lives here (the container default is 64 MiB)
            emptyDir: {medium: Memory, sizeLimit: 3Gi}
          - name: dataset-cache   # the evaluation datasets and the encoder, for the driver's own stages
            emptyDir: {sizeLimit: 60Gi}
          - name: ray-logs   # Ray's session: logs and spilled objects of the driver's 2 GB store
            emptyDir: {sizeLimit: 30Gi}
  workerGroupSpecs:
    - groupName: map-workers
      replicas: 0
      minReplicas: 0
      maxReplicas: 16
      rayStartParams:
        # Placement by node group: map and generate units ask for marepo_map (the mapfree-paper preset's
        # map/generate.resources), so only this group runs them; never the 8-GPU train node.
        resources: '"{\"marepo_map\": 1000}"'
        object-store-memory: "8000000000"   # 8 GB; /dev/shm below is 9 GiB
      template:
        spec:
          serviceAccountName: marepo-ray
          automountServiceAccountToken: false   # workers do not call the Kubernetes API
          securityContext: *pod-security
          # The ACE buffer peaks at 2 x 8.3 GB while it is assembled: a 24 GB GPU per head.
          nodeSelector: {node.kubernetes.io/instance-type: g5.2xlarge}   # 8 vCPU, 32 GiB, 1x A10G 24 GB
          affinity:   # spot preferred: units are idempotent and short, a preempted one is redone alone
            nodeAffinity:
              preferredDuringSchedulingIgnoredDuringExecution:
                - weight: 100
                  preference:
                    matchExpressions: [{key: karpenter.sh/capacity-type, operator: In, values: [spot]}]
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: ghcr.io/marepo-scale/marepo-cuda:0.1.0
              securityContext: *container-security
              resources:
                requests: {cpu: "7", memory: 28Gi, nvidia.com/gpu: "1", ephemeral-storage: 120Gi}
                limits: {cpu: "7", memory: 28Gi, nvidia.com/gpu: "1", ephemeral-storage: 120Gi}
              env: *marepo-env
              volumeMounts:
                - {name: dshm, mountPath: /dev/shm}
                - {name: dataset-cache, mountPath: /cache}
                - {name: ray-logs, mountPath: /tmp/ray}
          volumes:
            - name: dshm   # Ray's object store needs more shared memory than the 64 MiB default
              emptyDir: {medium: Memory, sizeLimit: 9Gi}
            - name: dataset-cache   # the scenes its map and generate units read
              emptyDir: {sizeLimit: 60Gi}
            - name: ray-logs   # logs and objects spilled from the 8 GB store
              emptyDir: {sizeLimit: 50Gi}
    - groupName: train-workers
      replicas: 0
      minReplicas: 0
      maxReplicas: 1
      rayStartParams:
        # Ray Train's workers ask for marepo_train (train.resources), all 8 on this one node (STRICT_PACK).
        resources: '"{\"marepo_train\": 1000}"'
        object-store-memory: "48000000000"   # 48 GB; /dev/shm below is 64 GiB (the rest for NCCL)
      template:
        metadata:
          annotations:
            karpenter.sh/do-not-disrupt: "true"   # a consolidation would cost a checkpoint interval
        spec:
          serviceAccountName: marepo-ray
          automountServiceAccountToken: false
          securityContext: *pod-security
          nodeSelector: {node.kubernetes.io/instance-type: p4d.24xlarge} # 96 vCPU, 1152 GiB, 8x A100 40 GB
          affinity: *on-demand
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: ghcr.io/marepo-scale/marepo-cuda:0.1.0
              securityContext: *container-security
              resources:
                requests: {cpu: "90", memory: 700Gi, nvidia.com/gpu: "8", ephemeral-storage: 270Gi}
                limits: {cpu: "90", memory: 700Gi, nvidia.com/gpu: "8", ephemeral-storage: 270Gi}
              env: *marepo-env
              volumeMounts:
                - {name: dshm, mountPath: /dev/shm}
                - {name: dataset-cache, mountPath: /cache}
                - {name: ray-logs, mountPath: /tmp/ray}
          volumes:
            - name: dshm   # NCCL between the 8 DDP workers and Ray's object store use shared memory
              emptyDir: {medium: Memory, sizeLimit: 64Gi}
            - name: dataset-cache   # the encoder and whatever the trainers fetch
              emptyDir: {sizeLimit: 60Gi}
            - name: ray-logs   # logs, objects spilled from the 48 GB store, checkpoints staged for upload
              emptyDir: {sizeLimit: 200Gi}
