# Which GPUs a torch CUDA build can run on, and which GPUs the instance types in infra/ carry.
# tests/test_infra.py reads the Dockerfile's torch build and every instance type the manifests and the
# launcher name, and fails unless the build has kernels for each GPU. A build runs on a GPU of compute
# capability X.Y if it ships SASS for sm_XZ with Z <= Y (same major version; NVIDIA's binary
# compatibility rule) or PTX for an architecture <= X.Y (compiled at load time; none of these builds
# ships PTX beyond what `archs` lists).
#
# verified: how the fact was checked on this project's machine (no GPU, no network beyond PyPI);
# `false` marks a fact taken from the source named but not checked here: such a build or GPU may not
# be used by the image (the test requires a verified torch build for the Dockerfile).

torch_builds:
  # key: the index the Dockerfile installs torch from (ARG TORCH_INDEX of its base-cuda stage)
  https://pypi.org/simple:
    torch: 2.13.0
    cuda: "13.0"
    archs: [sm_75, sm_80, sm_86, sm_90, sm_100, sm_120]
    source: >-
      the wheel itself: torch-2.13.0-cp311-cp311-manylinux_2_28_x86_64.whl from PyPI (`pip download
      torch==2.13.0`): torch/version.py says __version__ '2.13.0+cu130', cuda '13.0'; the arch list
      compiled into torch/lib/libtorch_python.so (the string torch.cuda.get_arch_list() returns) is
      "sm_75 sm_80 sm_86 sm_90 sm_100 sm_120"; its metadata requires cuda-toolkit==13.0.3
    verified: true
  https://download.pytorch.org/whl/cu130:
    torch: 2.13.0
    cuda: "13.0"
    archs: [sm_75, sm_80, sm_86, sm_90, sm_100, sm_120]
    source: >-
      PyTorch's wheel index; the same build as PyPI's (both +cu130), per the PyTorch release matrix
    verified: false
  https://download.pytorch.org/whl/cu128:
    torch: 2.13.0
    cuda: "12.8"
    archs: [sm_75, sm_80, sm_86, sm_90, sm_100, sm_120]
    source: >-
      PyTorch release notes (2.8 on): CUDA 12.8+ builds dropped Maxwell, Pascal and Volta (sm_50,
      sm_60, sm_70); not checked for 2.13 (the index is not reachable here)
    verified: false
  https://download.pytorch.org/whl/cu126:
    torch: 2.13.0
    cuda: "12.6"
    archs: [sm_50, sm_60, sm_70, sm_75, sm_80, sm_86, sm_90]
    source: >-
      PyTorch release notes / RELEASE.md matrix up to 2.9 (the CUDA 12.6 build kept Volta); whether
      torch 2.13 still ships a cu126 build is not known here (the index is not reachable)
    verified: false
  https://download.pytorch.org/whl/cpu:
    torch: 2.13.0
    cuda: null
    archs: []
    source: >-
      the installed CPU wheel (2.13.0+cpu): torch.version.cuda is None, torch.cuda.get_arch_list() is []
    verified: true

# NVIDIA compute capability of each GPU (NVIDIA's CUDA GPU list). Not checkable without the GPU: the
# figures are NVIDIA's published ones.
gpus:
  T4: {compute_capability: "7.5"}
  V100: {compute_capability: "7.0"}
  A10G: {compute_capability: "8.6"}
  A100: {compute_capability: "8.0"}
  H100: {compute_capability: "9.0"}

# AWS instance types named in infra/ (AWS's instance type specifications): what one node offers.
instance_types:
  g4dn.2xlarge: {vcpus: 8, memory_gib: 32, gpu: T4, gpus: 1, gpu_memory_gb: 16}
  g5.2xlarge: {vcpus: 8, memory_gib: 32, gpu: A10G, gpus: 1, gpu_memory_gb: 24}
  p3dn.24xlarge: {vcpus: 96, memory_gib: 768, gpu: V100, gpus: 8, gpu_memory_gb: 32}
  p4d.24xlarge: {vcpus: 96, memory_gib: 1152, gpu: A100, gpus: 8, gpu_memory_gb: 40}
