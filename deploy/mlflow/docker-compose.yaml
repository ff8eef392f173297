# An MLflow tracking server with a SQL backend (PostgreSQL) and an S3 artifact store (MinIO),
# artifacts proxied through the server (clients need no S3 credentials).
#   cp deploy/mlflow/mlflow.env.example deploy/mlflow/mlflow.env   # then set the passwords
#   docker compose -f deploy/mlflow/docker-compose.yaml --env-file deploy/mlflow/mlflow.env up -d
#   export MLFLOW_TRACKING_URI=http://MLFLOW_HOST:5000
# Postgres and MinIO are not published; put the server itself behind your network's access
# control (or MLflow's basic-auth app, deploy/README.md).
name: lle-mlflow
services:
  postgres:
    image: postgres:17
    restart: unless-stopped
    environment:
      POSTGRES_USER: mlflow
      POSTGRES_PASSWORD: ${POSTGRES_PASSWORD:?set in mlflow.env}
      POSTGRES_DB: mlflow
    volumes: [pgdata:/var/lib/postgresql/data]
    healthcheck:
      test: ["CMD-SHELL", "pg_isready -U mlflow -d mlflow"]
      interval: 5s
      retries: 20
  minio:
    image: minio/minio:RELEASE.2025-04-22T22-12-26Z
    restart: unless-stopped
    command: server /data
    environment:
      MINIO_ROOT_USER: ${AWS_ACCESS_KEY_ID:?set in mlflow.env}
      MINIO_ROOT_PASSWORD: ${AWS_SECRET_ACCESS_KEY:?set in mlflow.env}
    volumes: [minio:/data]
  create-bucket:
    image: minio/mc:RELEASE.2025-04-16T18-13-26Z
    depends_on: [minio]
    entrypoint: >-
      sh -c "until mc alias set local http://minio:9000 $$AWS_ACCESS_KEY_ID $$AWS_SECRET_ACCESS_KEY;
      do sleep 1; done; mc mb --ignore-existing local/mlflow-artifacts"
    environment:
      AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID}
      AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY}
  mlflow:
    build: {context: ., dockerfile: Dockerfile}
    image: lle-mlflow:3.18.0
    restart: unless-stopped
    depends_on:
      postgres: {condition: service_healthy}
      create-bucket: {condition: service_completed_successfully}
    environment:
      MLFLOW_S3_ENDPOINT_URL: http://minio:9000
      AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID}
      AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY}
    command:
      - mlflow
      - server
      - --host=0.0.0.0
      - --port=5000
      - --backend-store-uri=postgresql://mlflow:${POSTGRES_PASSWORD}@postgres:5432/mlflow
      - --artifacts-destination=s3://mlflow-artifacts
      - --serve-artifacts
      - --workers=4
      - --allowed-hosts=${MLFLOW_ALLOWED_HOSTS:-localhost:5000,127.0.0.1:5000}
    ports: ["5000:5000"]
volumes:
  pgdata: {}
  minio: {}
