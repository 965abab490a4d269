# Where the KubeRay kinds keep their containers, for kustomize's image transformer.
images:
  - kind: RayCluster
    path: spec/headGroupSpec/template/spec/containers[]/image
  - kind: RayCluster
    path: spec/workerGroupSpecs[]/template/spec/containers[]/image
  - kind: RayJob
    path: spec/submitterPodTemplate/spec/containers[]/image
