# In-cluster MLflow tracking server: PostgreSQL backend (connection URI from a Secret created out of
# band: kubectl -n marepo create secret generic marepo-mlflow-db --from-literal=uri=postgresql://...),
# artifacts proxied to the object store through its own service account's IAM role. ClusterIP only,
# and network-policies.yaml admits only the Ray pods and the submitter; reach the UI with
# `kubectl -n marepo port-forward svc/marepo-mlflow 5000:5000`.
# --allowed-hosts: MLflow (>= 3.18) answers 403 to a Host header it does not list; with the flag set,
# its defaults (localhost, private IPs) no longer apply, so every name used to reach it is listed,
# with the port, as clients send it (tests/test_infra.py sends each to a real `mlflow server`).
apiVersion: apps/v1
kind: Deployment
metadata:
  name: marepo-mlflow
  namespace: marepo
spec:
  replicas: 1
  selector:
    matchLabels: {app: marepo-mlflow}
  template:
    metadata:
      labels: {app: marepo-mlflow}
    spec:
      serviceAccountName: marepo-mlflow
      securityContext:
        runAsNonRoot: true
        runAsUser: 1000
        runAsGroup: 100
        seccompProfile: {type: RuntimeDefault}
      containers:
        - name: mlflow
          image: ghcr.io/marepo-scale/marepo-cpu:0.1.0
          args:
            - mlflow
            - server
            - --host=0.0.0.0
            - --port=5000
            - --workers=2
            - --artifacts-destination=s3://marepo/mlflow
            - --serve-artifacts
            - --allowed-hosts=marepo-mlflow:5000,marepo-mlflow.marepo:5000,marepo-mlflow.marepo.svc:5000,marepo-mlflow.marepo.svc.cluster.local:5000,localhost:5000,127.0.0.1:5000
          securityContext:
            runAsNonRoot: true
            allowPrivilegeEscalation: false
            capabilities: {drop: [ALL]}
            seccompProfile: {type: RuntimeDefault}
          env:
            - name: MLFLOW_BACKEND_STORE_URI
              valueFrom:
                secretKeyRef: {name: marepo-mlflow-db, key: uri}
            - {name: AWS_DEFAULT_REGION, value: us-east-1}
            - {name: MLFLOW_SERVER_ENABLE_JOB_EXECUTION, value: "false"}
            - {name: MLFLOW_DISABLE_TELEMETRY, value: "true"}
          ports:
            - {containerPort: 5000, name: http}
          readinessProbe:
            httpGet: {path: /health, port: 5000}   # /health is exempt from the Host check
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {cpu: "2", memory: 4Gi}
---
apiVersion: v1
kind: Service
metadata:
  name: marepo-mlflow
  namespace: marepo
spec:
  type: ClusterIP
  selector: {app: marepo-mlflow}
  ports:
    - {name: http, port: 5000, targetPort: 5000}
