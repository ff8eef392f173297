#!/usr/bin/env bash
# The same tracking server without containers, on a VM with PostgreSQL and an S3 bucket,
# behind MLflow's basic-auth app:
#   pip install "mlflow[auth]==3.18.0" "Flask-WTF==1.3.0" "psycopg2-binary==2.9.13" "boto3==1.45.1"
#   export MLFLOW_BACKEND_URI=postgresql://mlflow:PASSWORD@DBHOST:5432/mlflow
#   export MLFLOW_ARTIFACTS=s3://BUCKET/mlflow-artifacts   # AWS credentials as usual
#   export MLFLOW_ALLOWED_HOSTS=mlflow.internal:5000
#   export MLFLOW_AUTH_CONFIG_PATH=/etc/mlflow/basic_auth.ini   # mode 600: admin login
#   export MLFLOW_FLASK_SERVER_SECRET_KEY=...
#   MLFLOW_HOST=10.0.0.5 deploy/mlflow/mlflow-server.sh      # the VM's private address
set -euo pipefail
exec mlflow server --app-name basic-auth \
  --host "${MLFLOW_HOST:-127.0.0.1}" --port "${MLFLOW_PORT:-5000}" \
  --backend-store-uri "${MLFLOW_BACKEND_URI:?postgresql://... of the SQL backend store}" \
  --artifacts-destination "${MLFLOW_ARTIFACTS:?s3://... of the artifact store}" \
  --serve-artifacts --workers "${MLFLOW_WORKERS:-4}" \
  --allowed-hosts "${MLFLOW_ALLOWED_HOSTS:-localhost:5000,127.0.0.1:5000}"
