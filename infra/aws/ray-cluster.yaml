# Ray cluster launcher (AWS): `ray up infra/aws/ray-cluster.yaml`, then
#   ray dashboard infra/aws/ray-cluster.yaml          # SSH tunnel to the head's 127.0.0.1:8265
#   marepo submit configs/mapfree-paper.yaml --address http://127.0.0.1:8265 --storage s3://marepo/runs
# CPU head on demand, T4 GPU workers on spot (g4dn: ~5 min per ACE head, spec), autoscaled 0..16.
# Object-store credentials come from the instance profile (IAM role); no keys in any file. Nodes use
# private IPs only (run `ray up` from inside the VPC or over VPN); the security group admits SSH and
# Ray ports from the VPC only. The dashboard binds to 127.0.0.1 on the head.
cluster_name: marepo
auth_mode: token      # `ray up` ships this machine's Ray token (~/.ray/auth_token) to the head
max_workers: 16
upscaling_speed: 1.0
idle_timeout_minutes: 10

provider:
  type: aws
  region: us-east-1
  availability_zone: us-east-1a,us-east-1b,us-east-1c
  cache_stopped_nodes: false   # spot nodes are terminated, not stopped
  use_internal_ips: true

auth:
  ssh_user: ubuntu

docker:
  image: ghcr.io/marepo-scale/marepo:0.1.0-cuda
  container_name: marepo_ray
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - --shm-size=8g
    - -v /data:/data:ro
    - --env AWS_DEFAULT_REGION=us-east-1
    - --env MLFLOW_DISABLE_TELEMETRY=true
    - --env RAY_USAGE_STATS_ENABLED=0

available_node_types:
  ray.head.cpu:
    resources: {CPU: 0}   # the head only drives; stage work goes to the GPU workers
    node_config:
      InstanceType: m6i.2xlarge
      ImageId: ami-0REPLACE_WITH_DEEP_LEARNING_AMI   # an AMI with Docker and the NVIDIA container toolkit
      IamInstanceProfile:
        Arn: arn:aws:iam::ACCOUNT_ID:instance-profile/marepo-ray-node
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}
  ray.worker.gpu-spot:
    min_workers: 0
    max_workers: 16
    resources: {}
    node_config:
      InstanceType: g4dn.2xlarge   # 1x T4 16 GB, 8 vCPU, 32 GiB
      ImageId: ami-0REPLACE_WITH_DEEP_LEARNING_AMI
      IamInstanceProfile:
        Arn: arn:aws:iam::ACCOUNT_ID:instance-profile/marepo-ray-node
      InstanceMarketOptions:
        MarketType: spot
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 200, VolumeType: gp3}

head_node_type: ray.head.cpu

file_mounts: {}
cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude: [".git", ".venv", "data", "runs", "mlruns", "bench_out"]
rsync_filter: [".gitignore"]

# The dataset (Map-free training scenes) is synced from the object store to local NVMe/EBS once per node.
initialization_commands:
  - sudo mkdir -p /data && sudo chown ubuntu /data
setup_commands:
  - test -d /data/mapfree || aws s3 sync --only-show-errors s3://marepo/datasets/mapfree /data/mapfree
head_setup_commands: []
worker_setup_commands: []

head_start_ray_commands:
  - ray stop
  - >-
    ulimit -n 65536; ray start --head --port=6379 --object-manager-port=8076
    --autoscaling-config=~/ray_bootstrap_config.yaml --dashboard-host=127.0.0.1 --disable-usage-stats
worker_start_ray_commands:
  - ray stop
  - ulimit -n 65536; ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076 --disable-usage-stats
