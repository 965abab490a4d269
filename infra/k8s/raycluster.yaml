# KubeRay RayCluster for the paper-scale run: a CPU-only head (schedules, runs the pipeline driver and
# the dashboard) and an autoscaled GPU worker group (ACE mapping, generation, Ray Train workers).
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
      num-cpus: "0"             # no stage work on the head: it only drives
      dashboard-host: "0.0.0.0" # inside the pod; the Service is ClusterIP, never public
    template:
      spec:
        serviceAccountName: marepo-ray
        containers:
          - name: ray-head
            image: ghcr.io/marepo-scale/marepo:0.1.0-cuda
            resources:
              requests: {cpu: "4", memory: 16Gi}
              limits: {cpu: "4", memory: 16Gi}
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
    - groupName: gpu-workers
      replicas: 0
      minReplicas: 0
      maxReplicas: 16
      rayStartParams: {}
      template:
        spec:
          serviceAccountName: marepo-ray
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
            - name: dshm   # Ray's object store and DDP need more shared memory than the 64 MiB default
              emptyDir: {medium: Memory, sizeLimit: 8Gi}
