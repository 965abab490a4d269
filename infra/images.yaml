# The container images of infra/. The project's own image is set in one place per tool: for
# Kubernetes the `images:` of infra/k8s/kustomization.yaml (add `digest: sha256:...` there after the
# push), for the launcher its `docker.image`, for compose the `build:` that makes it. Every other image
# must be referenced by digest (name:tag@sha256:...); those below are still referenced by tag because
# this project's machine cannot reach a registry: someone with registry access looks each digest up
# (`docker buildx imagetools inspect NAME:TAG`), writes it where the image is set (the file named) and
# removes the line. tests/test_infra.py fails on any image that is neither pinned nor listed here.
own:
  - ghcr.io/marepo-scale/marepo-cuda
  - ghcr.io/marepo-scale/marepo-cpu
unpinned:
  rayproject/ray:${RAY_VERSION}-${PYTHON_TAG}-cpu: infra/docker/Dockerfile (FROM; 2.61.0-py311-cpu)
  rayproject/ray:${RAY_VERSION}-${PYTHON_TAG}-gpu: infra/docker/Dockerfile (FROM; 2.61.0-py311-gpu)
  chrislusf/seaweedfs:4.48: infra/compose/docker-compose.yaml
  postgres:17: infra/compose/docker-compose.yaml
  redis:7.4: infra/overlays/gcs-ft/kustomization.yaml (images)
  amazon/aws-cli:2.27.0: infra/overlays/dataset-volume/kustomization.yaml (images)
