# The dataset volume, read-only, at /data in the head and in every worker group.
- {op: add, path: /spec/headGroupSpec/template/spec/volumes/-,
   value: {name: dataset, persistentVolumeClaim: {claimName: marepo-dataset, readOnly: true}}}
- {op: add, path: /spec/headGroupSpec/template/spec/containers/0/volumeMounts/-,
   value: {name: dataset, mountPath: /data, readOnly: true}}
- {op: add, path: /spec/workerGroupSpecs/0/template/spec/volumes/-,
   value: {name: dataset, persistentVolumeClaim: {claimName: marepo-dataset, readOnly: true}}}
- {op: add, path: /spec/workerGroupSpecs/0/template/spec/containers/0/volumeMounts/-,
   value: {name: dataset, mountPath: /data, readOnly: true}}
- {op: add, path: /spec/workerGroupSpecs/1/template/spec/volumes/-,
   value: {name: dataset, persistentVolumeClaim: {claimName: marepo-dataset, readOnly: true}}}
- {op: add, path: /spec/workerGroupSpecs/1/template/spec/containers/0/volumeMounts/-,
   value: {name: dataset, mountPath: /data, readOnly: true}}
