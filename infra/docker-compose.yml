# Production form of infra/stack.sh: Prefect server and MLflow server on Postgres, MLflow
# artifacts in MinIO (S3), a process worker running the flow `adapt`.
#
#   docker compose -f infra/docker-compose.yml up -d
#   docker compose -f infra/docker-compose.yml run --rm worker sh -c "prefect --no-prompt deploy --all --prefect-file infra/prefect.yaml && python -m flows.zombies"
#   PREFECT_API_URL=http://HOST:4200/api prefect deployment run 'adapt/on-demand' -p data_dir=/data/<capture>
#
# Captures are mounted at /data (MLC_DATA_HOST); the work directory of the runs (tables, caches,
# checkpoints) is the volume mlc-work. Change the passwords below (or set them in a .env file).
name: mlc360

x-secrets: &secrets
  POSTGRES_USER: ${POSTGRES_USER:-mlc}
  POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:-change-me}

services:
  postgres:
    image: postgres:15  # the major version of Debian 12's postgresql package, which tests/test_stack.py runs
    environment:
      <<: *secrets
      POSTGRES_DB: prefect
    volumes:
      - postgres:/var/lib/postgresql/data
      - ./postgres-init.sql:/docker-entrypoint-initdb.d/init.sql:ro
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U $${POSTGRES_USER} -d prefect"]
      interval: 5s
      retries: 20

  minio:
    image: minio/minio:latest
    command: server /data --console-address :9001
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-mlc}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-change-me-too}
    ports: ["9000:9000", "9001:9001"]
    volumes:
      - minio:/data
    healthcheck:
      test: ["CMD", "mc", "ready", "local"]
      interval: 5s
      retries: 20

  minio-bucket:
    image: minio/mc:latest
    depends_on:
      minio: {condition: service_healthy}
    entrypoint: >-
      sh -c "mc alias set store http://minio:9000 $${MINIO_ROOT_USER} $${MINIO_ROOT_PASSWORD}
      && mc mb --ignore-existing store/mlflow"
    environment:
      MINIO_ROOT_USER: ${MINIO_ROOT_USER:-mlc}
      MINIO_ROOT_PASSWORD: ${MINIO_ROOT_PASSWORD:-change-me-too}

  prefect-server:
    image: prefecthq/prefect:3.9.8-python3.11  # the version of constraints.txt
    command: prefect server start --host 0.0.0.0 --port 4200
    environment:
      PREFECT_API_DATABASE_CONNECTION_URL: postgresql+asyncpg://${POSTGRES_USER:-mlc}:${POSTGRES_PASSWORD:-change-me}@postgres:5432/prefect
      PREFECT_SERVER_ANALYTICS_ENABLED: "false"
      PREFECT_UI_API_URL: http://localhost:4200/api
    ports: ["4200:4200"]
    depends_on:
      postgres: {condition: service_healthy}
    healthcheck:
      test: ["CMD", "python", "-c", "import urllib.request; urllib.request.urlopen('http://127.0.0.1:4200/api/health', timeout=2)"]
      interval: 5s
      retries: 30

  # The global concurrency limits the flow takes its turns on (flows/stages.py), as infra/stack.sh creates them:
  # one fine-tune at a time per GPU (MLC_FINE_TUNE_LIMIT), one registration at a time.
  prefect-limits:
    image: prefecthq/prefect:3.9.8-python3.11
    command: >-
      sh -c "(prefect gcl inspect mlc-fine-tune >/dev/null 2>&1 || prefect gcl create mlc-fine-tune --limit ${MLC_FINE_TUNE_LIMIT:-1})
      && (prefect gcl inspect mlc-registry >/dev/null 2>&1 || prefect gcl create mlc-registry --limit 1)"
    environment:
      PREFECT_API_URL: http://prefect-server:4200/api
    depends_on:
      prefect-server: {condition: service_healthy}

  mlflow:
    image: ghcr.io/mlflow/mlflow:v3.18.0  # the version of constraints.txt
    command: >-
      sh -c "pip install --quiet "psycopg[binary]==3.3.10" boto3==1.45.1 &&
      mlflow server --host 0.0.0.0 --port 5000
      --backend-store-uri postgresql+psycopg://$${POSTGRES_USER}:$${POSTGRES_PASSWORD}@postgres:5432/mlflow
      --artifacts-destination s3://mlflow/"
    environment:
      <<: *secrets
      MLFLOW_S3_ENDPOINT_URL: http://minio:9000
      AWS_ACCESS_KEY_ID: ${MINIO_ROOT_USER:-mlc}
      AWS_SECRET_ACCESS_KEY: ${MINIO_ROOT_PASSWORD:-change-me-too}
    ports: ["5000:5000"]
    depends_on:
      postgres: {condition: service_healthy}
      minio-bucket: {condition: service_completed_successfully}

  worker:
    build:
      context: ..
      dockerfile: infra/Dockerfile
    command: prefect worker start --pool mlc-process --type process
    environment:
      PREFECT_API_URL: http://prefect-server:4200/api
      MLFLOW_TRACKING_URI: http://mlflow:5000
      MLC_WORK_POOL: mlc-process
      MLC_WORKDIR: /work
      MLC_NIGHTLY_DATA_DIR: /data/nightly
      # The capture folder the watcher looks at and the runs its arrivals trigger (docs/scheduling.md).
      MLC_WATCH_DATA_DIR: ${MLC_WATCH_DATA_DIR:-/data/nightly}
      MLC_ARRIVAL_QUIET: ${MLC_ARRIVAL_QUIET:-PT60S}
      MLC_ARRIVAL_EPOCHS: ${MLC_ARRIVAL_EPOCHS:-10}
      MLC_ANNOUNCE_AGAIN_AFTER_S: ${MLC_ANNOUNCE_AGAIN_AFTER_S:-3600}
      # Heartbeats of the flow runs, and how long a silent one lives before it is marked Crashed (flows/zombies.py).
      PREFECT_FLOWS_HEARTBEAT_FREQUENCY: ${PREFECT_FLOWS_HEARTBEAT_FREQUENCY:-30}
      MLC_ZOMBIE_AFTER_S: ${MLC_ZOMBIE_AFTER_S:-120}
    volumes:
      - ${MLC_DATA_HOST:-./data}:/data:ro
      - mlc-work:/work  # a local volume: runs take turns on a file lock in it (flows/work_turns.py)
    depends_on:
      prefect-server: {condition: service_healthy}
      prefect-limits: {condition: service_completed_successfully}
      mlflow: {condition: service_started}

volumes:
  postgres:
  minio:
  mlc-work:
