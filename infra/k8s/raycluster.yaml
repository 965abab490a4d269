# KubeRay RayCluster for the paper-scale run: a head (runs the pipeline driver, the dashboard, and the
# driver-side stages finetune/evaluate on its GPU; no Ray tasks: num-cpus/num-gpus 0) and two autoscaled
# worker groups whose resources fit every request of the mapfree-paper preset (tests/test_infra.py):
#   map-workers    1 GPU (24 GB), 7 CPUs: one ACE head (map: 4 CPU, 1 GPU) or two generate units (3 CPU, 0.5 GPU)
#   train-workers  8 GPUs (32 GB), 90 CPUs: the 8 Ray Train workers (7 CPU, 1 GPU each), DDP over NCCL;
#                  its 32 GB GPUs also hold an ACE head, should the scheduler place one there
# Requires KubeRay >= 1.5.1 (token auth) and the NVIDIA device plugin.
#   kubectl apply -f infra/k8s/namespace.yaml -f infra/k8s/raycluster.yaml
# Object-store access: the pods' service account is bound to an IAM role (EKS IRSA / GKE Workload
# Identity); no keys in any file. The dashboard and GCS are reachable only inside the cluster
# (ClusterIP); use `kubectl -n marepo port-forward svc/marepo-ray-head-svc 8265:8265` to reach them.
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
  headGroupSpec:
    serviceType: ClusterIP
    rayStartParams:
      num-cpus: "0"             # no Ray tasks on the head: it only drives
      num-gpus: "0"             # its GPU is for the driver's own stages (finetune, evaluate)
      dashboard-host: "0.0.0.0" # inside the pod; the Service is ClusterIP, never public
    template:
      spec:
        serviceAccountName: marepo-ray
        nodeSelector: {node.kubernetes.io/instance-type: g4dn.2xlarge}   # 8 vCPU, 32 GiB, 1x T4 16 GB
        tolerations:
          - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
        containers:
          - name: ray-head
            image: ghcr.io/marepo-scale/marepo:0.1.0-cuda
            resources:
              requests: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1"}
              limits: {cpu: "4", memory: 16Gi, nvidia.com/gpu: "1"}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
            env: &marepo-env
              - {name: AWS_DEFAULT_REGION, value: us-east-1}
              - {name: MLFLOW_TRACKING_URI, value: "http://marepo-mlflow.marepo.svc.cluster.local:5000"}
              - {name: MLFLOW_DISABLE_TELEMETRY, value: "true"}
              - {name: RAY_USAGE_STATS_ENABLED, value: "0"}
            volumeMounts:
              - {name: dataset, mountPath: /data, readOnly: true}
        volumes:
          - name: dataset
            persistentVolumeClaim: {claimName: marepo-dataset, readOnly: true}
  workerGroupSpecs:
    - groupName: map-workers
      replicas: 0
      minReplicas: 0
      maxReplicas: 16
      rayStartParams:
        # Placement by node group: map and generate units ask for marepo_map (the mapfree-paper preset's
        # map/generate.resources), so only this group runs them; never the 8-GPU train node.
        resources: '"{\"marepo_map\": 1000}"'
      template:
        spec:
          serviceAccountName: marepo-ray
          # The ACE buffer peaks at 2 x 8.3 GB while it is assembled: a 24 GB GPU per head.
          nodeSelector: {node.kubernetes.io/instance-type: g5.2xlarge}   # 8 vCPU, 32 GiB, 1x A10G 24 GB
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: ghcr.io/marepo-scale/marepo:0.1.0-cuda
              resources:
                requests: {cpu: "7", memory: 28Gi, nvidia.com/gpu: "1"}
                limits: {cpu: "7", memory: 28Gi, nvidia.com/gpu: "1"}
              env: *marepo-env
              volumeMounts:
                - {name: dataset, mountPath: /data, readOnly: true}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: dataset
              persistentVolumeClaim: {claimName: marepo-dataset, readOnly: true}
            - name: dshm   # Ray's object store needs more shared memory than the 64 MiB default
              emptyDir: {medium: Memory, sizeLimit: 8Gi}
    - groupName: train-workers
      replicas: 0
      minReplicas: 0
      maxReplicas: 1
      rayStartParams:
        # Ray Train's workers ask for marepo_train (train.resources), all 8 on this one node (STRICT_PACK).
        resources: '"{\"marepo_train\": 1000}"'
      template:
        spec:
          serviceAccountName: marepo-ray
          nodeSelector: {node.kubernetes.io/instance-type: p3dn.24xlarge} # 96 vCPU, 768 GiB, 8x V100 32 GB
          tolerations:
            - {key: nvidia.com/gpu, operator: Exists, effect: NoSchedule}
          containers:
            - name: ray-worker
              image: ghcr.io/marepo-scale/marepo:0.1.0-cuda
              resources:
                requests: {cpu: "90", memory: 700Gi, nvidia.com/gpu: "8"}
                limits: {cpu: "90", memory: 700Gi, nvidia.com/gpu: "8"}
              env: *marepo-env
              volumeMounts:
                - {name: dataset, mountPath: /data, readOnly: true}
                - {name: dshm, mountPath: /dev/shm}
          volumes:
            - name: dataset
              persistentVolumeClaim: {claimName: marepo-dataset, readOnly: true}
            - name: dshm   # NCCL between the 8 DDP workers and Ray's object store use shared memory
              emptyDir: {medium: Memory, sizeLimit: 64Gi}
