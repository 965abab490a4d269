# marepo-scale runtime image: Ray 2.61 + torch + the package, for the KubeRay pods, the cluster
# launcher's docker nodes and the compose MLflow server.
#
#   docker build -f infra/docker/Dockerfile -t ghcr.io/marepo-scale/marepo:0.1.0-cuda .
#   docker build -f infra/docker/Dockerfile --build-arg VARIANT=cpu -t ghcr.io/marepo-scale/marepo:0.1.0-cpu .
#
# The build context is the repository root; infra/docker/Dockerfile.dockerignore keeps data, runs and
# environments out of it. No credentials are baked in: S3 and MLflow settings come from the
# environment at run time (IAM role / Kubernetes service account / compose env).
ARG VARIANT=cuda

FROM nvidia/cuda:12.8.1-cudnn-runtime-ubuntu24.04 AS base-cuda
ARG TORCH_INDEX=https://download.pytorch.org/whl/cu128

FROM ubuntu:24.04 AS base-cpu
ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu

FROM base-${VARIANT}
ARG TORCH_VERSION=2.13.0
ARG RAY_VERSION=2.61.0
ENV DEBIAN_FRONTEND=noninteractive PIP_NO_CACHE_DIR=1 PYTHONUNBUFFERED=1 \
    VIRTUAL_ENV=/opt/venv PATH=/opt/venv/bin:$PATH \
    MLFLOW_DISABLE_TELEMETRY=true RAY_USAGE_STATS_ENABLED=0
RUN apt-get update \
 && apt-get install -y --no-install-recommends python3 python3-venv python3-dev libgl1 libglib2.0-0 \
      ca-certificates curl rsync openssh-client tini \
 && rm -rf /var/lib/apt/lists/* \
 && python3 -m venv /opt/venv
# torch first and pinned, from the index of the chosen variant (an unpinned torch pulls a different build).
RUN pip install --upgrade pip \
 && pip install "torch==${TORCH_VERSION}" --index-url "${TORCH_INDEX}"
# Dependencies before the source, so code changes do not reinstall them. psycopg2 is for the MLflow
# server's PostgreSQL backend (infra/compose); Ray is pinned to the clusters' rayVersion.
COPY pyproject.toml README.md /app/
RUN pip install "ray[default,data,train]==${RAY_VERSION}" "torch==${TORCH_VERSION}" psycopg2-binary \
      numpy opencv-python-headless pyarrow boto3 mlflow pyyaml tqdm scipy matplotlib
COPY marepo /app/marepo
COPY pipelines /app/pipelines
COPY orchestration /app/orchestration
COPY configs /app/configs
# The default encoder (encoder.path, relative to the source tree).
COPY weights /app/weights
# Editable, so the presets in /app/configs resolve and `marepo run configs/<preset>.yaml` works from /app.
RUN pip install --no-deps -e /app && marepo --help > /dev/null
# KubeRay and the cluster launcher expect a non-root user with a writable home (uid 1000).
RUN (id -u ubuntu >/dev/null 2>&1 && usermod -l ray -d /home/ray -m ubuntu) || useradd -m -u 1000 ray \
 && chown -R 1000:1000 /app
USER 1000
WORKDIR /app
ENTRYPOINT ["tini", "--"]
CMD ["marepo", "--help"]
