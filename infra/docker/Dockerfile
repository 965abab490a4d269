# marepo-scale runtime image: rayproject/ray (user `ray`, uid 1000, gid 100, as KubeRay and the cluster
# launcher's docker runner expect; the pods run it as that user, without privilege escalation) + torch
# + the package installed from its wheel, every Python package at the version constraints.txt pins
# (the same file scripts/bootstrap.sh installs from), for the KubeRay pods, the launcher's docker
# nodes and the compose Ray head and MLflow server.
#
#   docker build --platform linux/amd64 -f infra/docker/Dockerfile -t ghcr.io/marepo-scale/marepo-cuda:0.1.0 .
#   docker build --platform linux/amd64 -f infra/docker/Dockerfile --build-arg VARIANT=cpu -t ghcr.io/marepo-scale/marepo-cpu:0.1.0 .
#
# CUDA build: torch 2.13.0 from PyPI, built with CUDA 13.0 for sm_75 sm_80 sm_86 sm_90 sm_100 sm_120
# (T4, A100, A10G, H100, B200, RTX 50xx and the like; no V100). infra/gpu-support.yaml lists the builds
# and the GPUs, tests/test_infra.py checks every GPU the manifests name against this build. CUDA 13.0
# needs an NVIDIA driver >= 580 on the nodes.
#
# The build context is the repository root; infra/docker/Dockerfile.dockerignore keeps data, runs and
# environments out of it. No credentials are baked in: S3 and MLflow settings come from the
# environment at run time (IAM role / Kubernetes service account / compose env).
ARG VARIANT=cuda
ARG RAY_VERSION=2.61.0
ARG PYTHON_TAG=py311

# The wheel: presets and the default encoder weights are package data, so no source tree is needed.
FROM rayproject/ray:${RAY_VERSION}-${PYTHON_TAG}-cpu AS wheel
COPY --chown=1000:100 pyproject.toml README.md /home/ray/src/
COPY --chown=1000:100 marepo /home/ray/src/marepo
COPY --chown=1000:100 pipelines /home/ray/src/pipelines
COPY --chown=1000:100 orchestration /home/ray/src/orchestration
COPY --chown=1000:100 weights /home/ray/src/weights
RUN pip wheel --no-deps -w /home/ray/dist /home/ray/src

FROM rayproject/ray:${RAY_VERSION}-${PYTHON_TAG}-gpu AS base-cuda
ARG TORCH_INDEX=https://pypi.org/simple

FROM rayproject/ray:${RAY_VERSION}-${PYTHON_TAG}-cpu AS base-cpu
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

FROM base-${VARIANT}
ARG TORCH_VERSION=2.13.0
ARG RAY_VERSION
ENV PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 MLFLOW_DISABLE_TELEMETRY=true RAY_USAGE_STATS_ENABLED=0
COPY constraints.txt /tmp/constraints.txt
# torch first and pinned, from the index of the chosen variant (an unpinned torch pulls a different build).
RUN pip install -c /tmp/constraints.txt "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"
# psycopg2 is for the MLflow server's PostgreSQL backend (infra/compose); Ray stays at the base image's
# version, the clusters' rayVersion.
COPY --from=wheel /home/ray/dist /tmp/dist
RUN pip install -c /tmp/constraints.txt /tmp/dist/*.whl "ray[default,data,train]==${RAY_VERSION}" \
      "torch==${TORCH_VERSION}" psycopg2-binary \
 && sudo rm -rf /tmp/dist /tmp/constraints.txt \
 && marepo config show mapfree-paper > /dev/null
USER ray
WORKDIR /home/ray
CMD ["marepo", "--help"]
