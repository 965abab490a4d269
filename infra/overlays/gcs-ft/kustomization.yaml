# GCS fault tolerance for long runs: the head's cluster state (GCS) is kept in an external Redis, so a
# restarted head pod takes the cluster back and the workers (their nodes, and the Jobs API's records)
# survive it. The driver itself runs on the head and is restarted by applying the RayJob again; it
# resumes from storage and the last training checkpoint. Create the password first:
#   kubectl -n marepo create secret generic marepo-redis --from-literal=password=$(openssl rand -hex 24)
#   kubectl apply -k infra/overlays/gcs-ft
apiVersion: kustomize.config.k8s.io/v1beta1
kind: Kustomization
resources:
  - ../../k8s
  - redis.yaml
images:
  - name: redis
    newTag: "7.4"
patches:
  - target: {group: ray.io, version: v1, kind: RayCluster, name: marepo-ray}
    patch: |-
      - op: add
        path: /spec/gcsFaultToleranceOptions
        value:
          redisAddress: "redis://marepo-redis.marepo.svc.cluster.local:6379"
          redisPassword:
            valueFrom:
              secretKeyRef: {name: marepo-redis, key: password}
