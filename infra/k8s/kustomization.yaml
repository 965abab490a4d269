# `kubectl apply -k infra/k8s`: every manifest of the run, with the images set in one place.
# Images by digest: after pushing, put each image's digest below (`docker buildx imagetools inspect
# IMAGE:TAG`, or the digest `docker push` prints) as `digest: sha256:...`; kustomize then writes
# IMAGE@sha256:... into every pod, so a re-pushed tag cannot change what runs. Overlays (infra/overlays/)
# build on this directory.
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - namespace.yaml
  - network-policies.yaml
  - disruption.yaml
  - mlflow.yaml
  - raycluster.yaml
  - rayjob.yaml
configurations:
  - kustomizeconfig.yaml
images:
  - name: ghcr.io/marepo-scale/marepo-cuda
    newTag: 0.1.0
  - name: ghcr.io/marepo-scale/marepo-cpu
    newTag: 0.1.0
