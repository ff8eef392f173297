# MLflow tracking server image: the MLflow version pinned in requirements.lock, the Postgres
# driver (SQL backend store) and boto3 (S3 / MinIO artifact store).
#   docker build -f deploy/mlflow/Dockerfile -t lle-mlflow:3.18.0 deploy/mlflow
FROM python:3.11-slim
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN pip install "mlflow==3.18.0" "psycopg2-binary==2.9.13" "boto3==1.44.23" \
 && useradd --create-home --uid 1000 mlflow
USER mlflow
EXPOSE 5000
