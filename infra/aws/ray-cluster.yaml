# Ray cluster launcher (AWS): `ray up infra/aws/ray-cluster.yaml`, then
#   ray dashboard infra/aws/ray-cluster.yaml          # SSH tunnel to the head's 127.0.0.1:8265
#   marepo submit configs/mapfree-paper.yaml --address http://127.0.0.1:8265 --storage s3://marepo/runs
# Node types fit every resource request of the mapfree-paper preset (tests/test_infra.py):
#   head         g4dn.2xlarge on demand: the driver and its finetune/evaluate stages (no Ray tasks: CPU/GPU 0)
#   map workers  g5.2xlarge spot (1x A10G 24 GB, 8 vCPU), 0..16: ACE mapping (4 CPU, 1 GPU; its buffer peaks
#                at 2 x 8.3 GB), generation (3 CPU, 0.5 GPU)
#   train worker p4d.24xlarge on demand (8x A100 40 GB, 96 vCPU), 0..1: the 8 Ray Train workers (7 CPU,
#                1 GPU each); its GPUs also hold an ACE head, should the scheduler place one there
# Every GPU type is one the image's torch build has kernels for (infra/gpu-support.yaml). The head and the
# train worker are on-demand instances (no InstanceMarketOptions), the map workers spot.
# Object store: Ray's default (30 % of the node's memory, at most 200 GB, capped by /dev/shm); each node
# type's --shm-size leaves it that whole default, so plasma is in shared memory, never on /tmp.
# The dataset is read from the bucket (run.dataset: s3://...), through each node's dataset cache.
# Object-store credentials come from the instance profile (IAM role); no keys in any file. Nodes use
# private IPs only (run `ray up` from inside the VPC or over VPN). Every node type names its security
# group, so the launcher creates none (its default group would admit SSH from 0.0.0.0/0): create one
# that admits SSH and all traffic from the VPC's CIDR and from itself only (docs/cluster.md has the
# commands) and put its id below. The dashboard binds to 127.0.0.1 on the head.
cluster_name: marepo
auth_mode: token      # `ray up` ships this machine's Ray token (~/.ray/auth_token) to the head
max_workers: 17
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
  # Based on rayproject/ray (user `ray` with passwordless sudo), as the launcher's docker runner expects.
  # The project's image, named here once for the launcher (by digest, image@sha256:..., once pushed).
  image: ghcr.io/marepo-scale/marepo-cuda:0.1.0
  container_name: marepo_ray
  pull_before_run: true
  head_run_options:
    - --shm-size=11g   # 30 % of the head's 32 GiB, with room
  run_options:
    - --ulimit nofile=65536:65536
    - --env AWS_DEFAULT_REGION=us-east-1
    - --env MLFLOW_DISABLE_TELEMETRY=true
    - --env RAY_USAGE_STATS_ENABLED=0

available_node_types:
  ray.head.gpu:
    resources: {CPU: 0, GPU: 0}   # no Ray tasks on the head; its GPU serves the driver's own stages
    node_config:
      InstanceType: g4dn.2xlarge
      ImageId: ami-0REPLACE_WITH_DEEP_LEARNING_AMI   # Docker, the NVIDIA container toolkit and the aws CLI
      SecurityGroupIds: [sg-0REPLACE_WITH_VPC_ONLY_GROUP]
      IamInstanceProfile:
        Arn: arn:aws:iam::ACCOUNT_ID:instance-profile/marepo-ray-node
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 300, VolumeType: gp3}
  ray.worker.map-spot:
    min_workers: 0
    max_workers: 16
    resources: {CPU: 8, GPU: 1, marepo_map: 1000}   # map and generate only (the preset's resources)
    docker:
      worker_run_options: [--shm-size=11g]   # 30 % of 32 GiB, with room
    node_config:
      InstanceType: g5.2xlarge     # 1x A10G 24 GB, 8 vCPU, 32 GiB
      ImageId: ami-0REPLACE_WITH_DEEP_LEARNING_AMI
      SecurityGroupIds: [sg-0REPLACE_WITH_VPC_ONLY_GROUP]
      IamInstanceProfile:
        Arn: arn:aws:iam::ACCOUNT_ID:instance-profile/marepo-ray-node
      InstanceMarketOptions:
        MarketType: spot
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 300, VolumeType: gp3}
  ray.worker.train:
    min_workers: 0
    max_workers: 1
    resources: {CPU: 96, GPU: 8, marepo_train: 1000}   # Ray Train only, all workers on one node
    docker:
      worker_run_options: [--shm-size=220g]   # Ray's 200 GB cap, with room for NCCL
    node_config:
      InstanceType: p4d.24xlarge   # 8x A100 40 GB, 96 vCPU, 1152 GiB
      ImageId: ami-0REPLACE_WITH_DEEP_LEARNING_AMI
      SecurityGroupIds: [sg-0REPLACE_WITH_VPC_ONLY_GROUP]
      IamInstanceProfile:
        Arn: arn:aws:iam::ACCOUNT_ID:instance-profile/marepo-ray-node
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 300, VolumeType: gp3}

head_node_type: ray.head.gpu

file_mounts: {}
cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude: [".git", ".venv", "data", "runs", "mlruns", "bench_out"]
rsync_filter: [".gitignore"]

# On each node before the container starts: the registry login a private image needs (the nodes'
# instance profile may read ECR: ecr:GetAuthorizationToken plus ecr:BatchGetImage/GetDownloadUrlForLayer
# on the repository). Uncomment and set the registry; a public image needs none.
initialization_commands: []
#  - aws ecr get-login-password --region us-east-1 | docker login --username AWS --password-stdin ACCOUNT_ID.dkr.ecr.us-east-1.amazonaws.com
setup_commands: []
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
