# Redis for the GCS: append-only file on a ReadWriteOnce volume, one replica, reachable only from the
# Ray head and from KubeRay's Redis cleanup Job (which deletes the cluster's keys when the RayCluster
# is deleted; without it the deletion waits out the Job's deadline and leaves the keys behind).
# The claim names gp2, the StorageClass every EKS cluster has (EBS through the EBS CSI driver, an EKS
# add-on, needed for any EBS volume since Kubernetes 1.23). For gp3 (cheaper, faster) create that
# class (docs/cluster.md) and change storageClassName below.
apiVersion: v1
kind: ServiceAccount
metadata:
  name: marepo-redis
  namespace: marepo
automountServiceAccountToken: false
---
apiVersion: v1
kind: PersistentVolumeClaim
metadata:
  name: marepo-redis
  namespace: marepo
spec:
  accessModes: [ReadWriteOnce]
  storageClassName: gp2
  resources:
    requests: {storage: 10Gi}
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: marepo-redis
  namespace: marepo
spec:
  replicas: 1
  strategy: {type: Recreate}   # one writer of the append-only file at a time
  selector:
    matchLabels: {app: marepo-redis}
  template:
    metadata:
      labels: {app: marepo-redis}
      annotations:
        karpenter.sh/do-not-disrupt: "true"
    spec:
      serviceAccountName: marepo-redis
      securityContext:
        runAsNonRoot: true
        runAsUser: 999   # the image's `redis` user
        runAsGroup: 999
        fsGroup: 999
        seccompProfile: {type: RuntimeDefault}
      affinity:
        nodeAffinity:
          requiredDuringSchedulingIgnoredDuringExecution:
            nodeSelectorTerms:
              - matchExpressions: [{key: karpenter.sh/capacity-type, operator: In, values: [on-demand]}]
              - matchExpressions: [{key: eks.amazonaws.com/capacityType, operator: In, values: [ON_DEMAND]}]
      containers:
        - name: redis
          image: redis
          args: ["--appendonly", "yes", "--dir", "/data", "--requirepass", "$(REDIS_PASSWORD)"]
          env:
            - name: REDIS_PASSWORD
              valueFrom:
                secretKeyRef: {name: marepo-redis, key: password}
          securityContext:
            runAsNonRoot: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
          ports:
            - {containerPort: 6379, name: redis}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {cpu: "1", memory: 2Gi}
          volumeMounts:
            - {name: data, mountPath: /data}
      volumes:
        - name: data
          persistentVolumeClaim: {claimName: marepo-redis}
---
apiVersion: v1
kind: Service
metadata:
  name: marepo-redis
  namespace: marepo
spec:
  type: ClusterIP
  selector: {app: marepo-redis}
  ports:
    - {name: redis, port: 6379, targetPort: 6379}
---
apiVersion: networking.k8s.io/v1
kind: NetworkPolicy
metadata:
  name: marepo-redis
  namespace: marepo
spec:
  podSelector:
    matchLabels: {app: marepo-redis}
  policyTypes: [Ingress]
  ingress:
    - from:
        - podSelector:
            matchLabels: {ray.io/cluster: marepo-ray, ray.io/node-type: head}
        - podSelector:   # KubeRay's cleanup Job pod: the head's template, labelled node-type redis-cleanup
            matchLabels: {ray.io/cluster: marepo-ray, ray.io/node-type: redis-cleanup}
      ports:
        - {protocol: TCP, port: 6379}
