# MLflow tracking server image: the MLflow version pinned in requirements.lock with its `auth`
# extra (the basic-auth app: logins in front of the server), the Postgres driver (SQL backend
# store) and boto3 (S3 artifact store).
#   docker build -f deploy/mlflow/Dockerfile -t lle-mlflow:3.18.0 deploy/mlflow
# The base image is pinned by exact version tag; pin it by digest in your registry mirror
# (deploy/README.md, "Images").
FROM python:3.11.14-slim-bookworm
ENV PIP_NO_CACHE_DIR=1 PIP_DISABLE_PIP_VERSION_CHECK=1
RUN pip install "mlflow[auth]==3.18.0" "Flask-WTF==1.3.0" "psycopg2-binary==2.9.13" \
        "boto3==1.45.1" \
 && useradd --create-home --uid 1000 mlflow
USER mlflow
WORKDIR /home/mlflow
EXPOSE 5000
