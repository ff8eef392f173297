# An MLflow tracking server with a SQL backend (PostgreSQL) and an S3 artifact store (the S3
# gateway of SeaweedFS: MinIO's community images are no longer published), artifacts proxied
# through the server (clients need no S3 credentials), logins in front (MLflow's basic-auth
# app: clients set MLFLOW_TRACKING_USERNAME / MLFLOW_TRACKING_PASSWORD).
#   cp deploy/mlflow/mlflow.env.example deploy/mlflow/mlflow.env   # then set the secrets
#   docker compose -f deploy/mlflow/docker-compose.yaml --env-file deploy/mlflow/mlflow.env up -d
#   export MLFLOW_TRACKING_URI=http://MLFLOW_HOST:5000
# Postgres and the S3 gateway are not published. Images are pinned by exact version tag; pin
# them by digest in your mirror (deploy/README.md, "Images").
name: lle-mlflow
services:
  postgres:
    image: postgres:17.6-bookworm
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
  s3:
    image: chrislusf/seaweedfs:4.47
    restart: unless-stopped
    entrypoint: ["/bin/sh", "-c"]
    command:
      - >-
        printf '{"identities": [{"name": "mlflow", "credentials": [{"accessKey": "%s",
        "secretKey": "%s"}], "actions": ["Admin", "Read", "Write", "List", "Tagging"]}]}'
        "$$AWS_ACCESS_KEY_ID" "$$AWS_SECRET_ACCESS_KEY" > /tmp/s3.json &&
        exec weed server -dir=/data -s3 -s3.port=8333 -s3.config=/tmp/s3.json
    environment:
      AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID:?set in mlflow.env}
      AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY:?set in mlflow.env}
    volumes: [s3data:/data]
  mlflow:
    build: {context: ., dockerfile: Dockerfile}
    image: lle-mlflow:3.18.0
    restart: unless-stopped
    depends_on:
      postgres: {condition: service_healthy}
      s3: {condition: service_started}
    environment:
      MLFLOW_S3_ENDPOINT_URL: http://s3:8333
      AWS_ENDPOINT_URL: http://s3:8333
      AWS_DEFAULT_REGION: us-east-1
      AWS_ACCESS_KEY_ID: ${AWS_ACCESS_KEY_ID}
      AWS_SECRET_ACCESS_KEY: ${AWS_SECRET_ACCESS_KEY}
      DB_URI: postgresql://mlflow:${POSTGRES_PASSWORD}@postgres:5432/mlflow
      ADMIN_PASSWORD: ${MLFLOW_ADMIN_PASSWORD:?set in mlflow.env}
      MLFLOW_FLASK_SERVER_SECRET_KEY: ${MLFLOW_FLASK_SERVER_SECRET_KEY:?set in mlflow.env}
      MLFLOW_AUTH_CONFIG_PATH: /tmp/basic_auth.ini
      MLFLOW_ALLOWED_HOSTS: ${MLFLOW_ALLOWED_HOSTS:-localhost:5000,127.0.0.1:5000}
    entrypoint: ["/bin/sh", "-c"]
    # Creates the bucket (MLflow does not), writes the basic-auth app's config, then serves
    # on the container's network behind that login.
    command:
      - >-
        python -c "import boto3; s3 = boto3.client('s3');
        names = [b['Name'] for b in s3.list_buckets()['Buckets']];
        'mlflow-artifacts' in names or s3.create_bucket(Bucket='mlflow-artifacts')" &&
        printf '[mlflow]\ndefault_permission = READ\ndatabase_uri = %s\nadmin_username = admin\nadmin_password = %s\nauthorization_function = mlflow.server.auth:authenticate_request_basic_auth\n'
        "$$DB_URI" "$$ADMIN_PASSWORD" > /tmp/basic_auth.ini &&
        exec mlflow server --app-name basic-auth --host 0.0.0.0 --port 5000
        --backend-store-uri "$$DB_URI" --artifacts-destination s3://mlflow-artifacts
        --serve-artifacts --workers 4 --allowed-hosts "$$MLFLOW_ALLOWED_HOSTS"
    ports: ["5000:5000"]
volumes:
  pgdata: {}
  s3data: {}
