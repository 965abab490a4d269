# Single-host services: an S3-compatible store (SeaweedFS), PostgreSQL, an MLflow tracking server
# whose artifacts live on that store, and a Ray head (dashboard / Jobs API) whose jobs reach both.
# Every port is published on 127.0.0.1 only. The marepo image is built from this repository on
# first `up` (or pulled, if you pushed it under the same tag).
# Secrets come from the shell environment, never from a file in the repository:
#   export MAREPO_S3_ACCESS_KEY=... MAREPO_S3_SECRET_KEY=... MAREPO_PG_PASSWORD=...
#   docker compose -f infra/compose/docker-compose.yaml up -d
# Then, for the pipeline on this host:
#   export AWS_ENDPOINT_URL=http://127.0.0.1:8333 AWS_ACCESS_KEY_ID=$MAREPO_S3_ACCESS_KEY \
#          AWS_SECRET_ACCESS_KEY=$MAREPO_S3_SECRET_KEY AWS_DEFAULT_REGION=us-east-1
#   marepo run configs/demo.yaml --storage s3://marepo/runs --mlflow-uri http://127.0.0.1:5000
# or as a Ray Job on the compose Ray head (the dataset from MAREPO_DATA_DIR, mounted at /data):
#   export MAREPO_RAY_TOKEN=$(openssl rand -hex 32); echo "$MAREPO_RAY_TOKEN" > ~/.ray/auth_token
#   marepo submit configs/demo.yaml --address http://127.0.0.1:8265 --storage s3://marepo/runs \
#     --mlflow-uri http://mlflow:5000 --set run.dataset=/data/demo --set encoder.path=/home/ray/anaconda3/share/marepo-scale/weights/ace_encoder_indoor.pt
# Third-party images are by tag until digests are filled in (infra/images.yaml lists them).
name: marepo

services:
  seaweedfs:
    image: chrislusf/seaweedfs:4.48
    command: >-
      mini -dir=/data -ip=seaweedfs -ip.bind=0.0.0.0 -s3.port=8333
      -s3.port.iceberg=0 -s3.port.lance=0 -webdav=false -admin.ui=false -master.telemetry=false
      -bucket=marepo,mlflow
    environment:
      AWS_ACCESS_KEY_ID: ${MAREPO_S3_ACCESS_KEY:?set MAREPO_S3_ACCESS_KEY}
      AWS_SECRET_ACCESS_KEY: ${MAREPO_S3_SECRET_KEY:?set MAREPO_S3_SECRET_KEY}
    ports:
      - "127.0.0.1:8333:8333"
    volumes:
      - s3-data:/data
    restart: unless-stopped

  postgres:
    image: postgres:17
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_DB: mlflow
      POSTGRES_PASSWORD: ${MAREPO_PG_PASSWORD:?set MAREPO_PG_PASSWORD}
    volumes:
      - pg-data:/var/lib/postgresql/data
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow -d mlflow"]
      interval: 5s
      timeout: 3s
      retries: 20
    restart: unless-stopped

  mlflow:
    image: ghcr.io/marepo-scale/marepo-cpu:0.1.0
    build: &marepo-build
      context: ../..
      dockerfile: infra/docker/Dockerfile
      args: {VARIANT: cpu}
    command:
      - mlflow
      - server
      - --host=0.0.0.0
      - --port=5000
      - --workers=2
      - --artifacts-destination=s3://mlflow/artifacts
      - --serve-artifacts
      # Every Host header it is reached by: `mlflow:5000` from the Ray head, the published port from
      # this host (MLflow >= 3.18 answers 403 to any other; the flag replaces its localhost default).
      - --allowed-hosts=mlflow:5000,localhost:5000,127.0.0.1:5000
    environment:
      MLFLOW_BACKEND_STORE_URI: postgresql://mlflow:${MAREPO_PG_PASSWORD:?set MAREPO_PG_PASSWORD}@postgres:5432/mlflow
      MLFLOW_S3_ENDPOINT_URL: http://seaweedfs:8333
      AWS_ACCESS_KEY_ID: ${MAREPO_S3_ACCESS_KEY:?set MAREPO_S3_ACCESS_KEY}
      AWS_SECRET_ACCESS_KEY: ${MAREPO_S3_SECRET_KEY:?set MAREPO_S3_SECRET_KEY}
      AWS_DEFAULT_REGION: us-east-1
      MLFLOW_SERVER_ENABLE_JOB_EXECUTION: "false"
      MLFLOW_DISABLE_TELEMETRY: "true"
    ports:
      - "127.0.0.1:5000:5000"
    depends_on:
      postgres:
        condition: service_healthy
      seaweedfs:
        condition: service_started
    restart: unless-stopped

  ray-head:
    image: ghcr.io/marepo-scale/marepo-cpu:0.1.0
    build: *marepo-build
    # The container's own address space: the dashboard listens on all of the container's interfaces,
    # the host publishes it on 127.0.0.1 only. Token auth as on the clusters (the token from the shell).
    command:
      - ray
      - start
      - --head
      - --block
      - --port=6379
      - --dashboard-host=0.0.0.0
      - --disable-usage-stats
      - --object-store-memory=3000000000   # 3 GB, inside shm_size: plasma in shared memory, not /tmp
    environment:
      RAY_AUTH_MODE: token
      RAY_AUTH_TOKEN: ${MAREPO_RAY_TOKEN:?set MAREPO_RAY_TOKEN}
      AWS_ENDPOINT_URL: http://seaweedfs:8333
      AWS_ACCESS_KEY_ID: ${MAREPO_S3_ACCESS_KEY:?set MAREPO_S3_ACCESS_KEY}
      AWS_SECRET_ACCESS_KEY: ${MAREPO_S3_SECRET_KEY:?set MAREPO_S3_SECRET_KEY}
      AWS_DEFAULT_REGION: us-east-1
      MLFLOW_TRACKING_URI: http://mlflow:5000
      MLFLOW_DISABLE_TELEMETRY: "true"
    shm_size: 4gb
    ports:
      - "127.0.0.1:8265:8265"
    volumes:
      - ${MAREPO_DATA_DIR:-./data}:/data:ro
    depends_on:
      mlflow:
        condition: service_started
    restart: unless-stopped

volumes:
  s3-data:
  pg-data:
