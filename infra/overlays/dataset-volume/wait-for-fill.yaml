# The RayJob's submitter pod waits until the fill Job has written its last word (fill-job.yaml): only
# then does it submit the run. It mounts the volume read-only, as the Ray pods do.
- {op: add, path: /spec/submitterPodTemplate/spec/volumes,
   value: [{name: dataset, persistentVolumeClaim: {claimName: marepo-dataset, readOnly: true}}]}
- op: add
  path: /spec/submitterPodTemplate/spec/initContainers
  value:
    - name: wait-for-dataset-fill
      image: submitter   # replaced by the submitter's own image (kustomization.yaml replacements)
      command: ["sh", "-c", "until test -f /data/.marepo-filled; do echo waiting for job/marepo-dataset-fill; sleep 30; done"]
      securityContext:
        runAsNonRoot: true
        allowPrivilegeEscalation: false
        capabilities: {drop: [ALL]}
        seccompProfile: {type: RuntimeDefault}
      resources:
        requests: {cpu: 50m, memory: 64Mi}
        limits: {cpu: 100m, memory: 128Mi}
      volumeMounts:
        - {name: dataset, mountPath: /data, readOnly: true}
