# The MLflow tracking stack on Kubernetes, in namespace `mlflow`: PostgreSQL (backend store),
# SeaweedFS's S3 gateway (artifact store; on AWS use an S3 bucket instead and drop it) and the
# MLflow server (deploy/mlflow/Dockerfile) behind MLflow's basic-auth app, proxying artifacts
# (clients need no S3 credentials). What the KubeRay manifests point at:
# http://mlflow.mlflow.svc.cluster.local:5000. The Secrets are created first (deploy/README.md):
#   kubectl create namespace mlflow
#   kubectl -n mlflow create secret generic mlflow-stack \
#       --from-literal=postgres-password=... --from-literal=s3-access-key=... \
#       --from-literal=s3-secret-key=... --from-literal=admin-password=... \
#       --from-literal=flask-secret-key=...
#   kubectl apply -f deploy/mlflow/kubernetes.yaml
# Checked against Kubernetes 1.33's schemas by tests/test_deploy.py.
apiVersion: v1
kind: ConfigMap
metadata:
  name: seaweedfs-s3
  namespace: mlflow
data:
  # SeaweedFS's S3 identities; the keys are filled in from the Secret at start (entrypoint).
  s3.json.template: |
    {"identities": [{"name": "mlflow",
      "credentials": [{"accessKey": "S3_ACCESS_KEY", "secretKey": "S3_SECRET_KEY"}],
      "actions": ["Admin", "Read", "Write", "List", "Tagging"]}]}
---
apiVersion: v1
kind: Service
metadata:
  name: postgres
  namespace: mlflow
spec:
  selector: {app.kubernetes.io/name: mlflow-postgres}
  ports: [{name: postgres, port: 5432, targetPort: 5432}]
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: mlflow-postgres
  namespace: mlflow
spec:
  serviceName: postgres
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: mlflow-postgres}
  template:
    metadata:
      labels: {app.kubernetes.io/name: mlflow-postgres}
    spec:
      containers:
        - name: postgres
          image: postgres:17.6-bookworm
          env:
            - {name: POSTGRES_USER, value: mlflow}
            - {name: POSTGRES_DB, value: mlflow}
            - name: POSTGRES_PASSWORD
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: postgres-password}}
            - {name: PGDATA, value: /var/lib/postgresql/data/pgdata}
          ports: [{containerPort: 5432, name: postgres}]
          readinessProbe:
            exec: {command: ["pg_isready", "-U", "mlflow", "-d", "mlflow"]}
            periodSeconds: 5
          volumeMounts: [{name: data, mountPath: /var/lib/postgresql/data}]
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 2Gi}
  volumeClaimTemplates:
    - metadata: {name: data}
      spec:
        accessModes: [ReadWriteOnce]
        resources: {requests: {storage: 20Gi}}
---
apiVersion: v1
kind: Service
metadata:
  name: s3
  namespace: mlflow
spec:
  selector: {app.kubernetes.io/name: mlflow-s3}
  ports: [{name: s3, port: 8333, targetPort: 8333}]
---
apiVersion: apps/v1
kind: StatefulSet
metadata:
  name: mlflow-s3
  namespace: mlflow
spec:
  serviceName: s3
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: mlflow-s3}
  template:
    metadata:
      labels: {app.kubernetes.io/name: mlflow-s3}
    spec:
      containers:
        - name: seaweedfs
          image: chrislusf/seaweedfs:4.47
          command: ["/bin/sh", "-c"]
          args:
            - >-
              sed -e "s/S3_ACCESS_KEY/$S3_ACCESS_KEY/" -e "s/S3_SECRET_KEY/$S3_SECRET_KEY/"
              /config/s3.json.template > /tmp/s3.json &&
              exec weed server -dir=/data -s3 -s3.port=8333 -s3.config=/tmp/s3.json
          env:
            - name: S3_ACCESS_KEY
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: s3-access-key}}
            - name: S3_SECRET_KEY
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: s3-secret-key}}
          ports: [{containerPort: 8333, name: s3}]
          volumeMounts:
            - {name: data, mountPath: /data}
            - {name: config, mountPath: /config}
          resources:
            requests: {cpu: 500m, memory: 1Gi}
            limits: {memory: 2Gi}
      volumes:
        - name: config
          configMap: {name: seaweedfs-s3}
  volumeClaimTemplates:
    - metadata: {name: data}
      spec:
        accessModes: [ReadWriteOnce]
        resources: {requests: {storage: 100Gi}}
---
apiVersion: v1
kind: Service
metadata:
  name: mlflow
  namespace: mlflow
spec:
  selector: {app.kubernetes.io/name: mlflow}
  ports: [{name: http, port: 5000, targetPort: 5000}]
---
apiVersion: apps/v1
kind: Deployment
metadata:
  name: mlflow
  namespace: mlflow
spec:
  replicas: 1
  selector:
    matchLabels: {app.kubernetes.io/name: mlflow}
  template:
    metadata:
      labels: {app.kubernetes.io/name: mlflow}
    spec:
      imagePullSecrets: [{name: lle-service-registry}]   # deploy/README.md: private registry
      initContainers:
        - name: create-bucket   # MLflow writes into the bucket but does not create it
          image: ghcr.io/OWNER/lle-mlflow:3.18.0
          command: ["python", "-c"]
          args:
            - |
              import time, boto3, botocore
              s3 = boto3.client("s3")
              for _ in range(60):
                  try:
                      if "mlflow-artifacts" not in [b["Name"] for b in s3.list_buckets()["Buckets"]]:
                          s3.create_bucket(Bucket="mlflow-artifacts")
                      break
                  except botocore.exceptions.EndpointConnectionError:
                      time.sleep(2)
              else:
                  raise SystemExit("S3 endpoint unreachable")
          env:
            - {name: AWS_ENDPOINT_URL, value: "http://s3.mlflow.svc.cluster.local:8333"}
            - {name: MLFLOW_S3_ENDPOINT_URL, value: "http://s3.mlflow.svc.cluster.local:8333"}
            - {name: AWS_DEFAULT_REGION, value: us-east-1}
            - name: AWS_ACCESS_KEY_ID
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: s3-access-key}}
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: s3-secret-key}}
      containers:
        - name: mlflow
          image: ghcr.io/OWNER/lle-mlflow:3.18.0
          command: ["/bin/sh", "-c"]
          # The basic-auth app's config (admin login, its user database) written at start
          # from the Secret, then the server on the pod's own address behind that login.
          args:
            - >-
              printf '[mlflow]\ndefault_permission = READ\ndatabase_uri = %s\nadmin_username = admin\nadmin_password = %s\nauthorization_function = mlflow.server.auth:authenticate_request_basic_auth\n'
              "$DB_URI" "$ADMIN_PASSWORD" > /tmp/basic_auth.ini &&
              exec mlflow server --app-name basic-auth --host "$POD_IP" --port 5000
              --backend-store-uri "$DB_URI"
              --artifacts-destination s3://mlflow-artifacts --serve-artifacts --workers 4
              --allowed-hosts "mlflow.mlflow.svc.cluster.local:5000,mlflow.mlflow:5000,localhost:5000"
          env:
            - {name: POD_IP, valueFrom: {fieldRef: {fieldPath: status.podIP}}}
            - name: POSTGRES_PASSWORD
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: postgres-password}}
            - {name: DB_URI, value: "postgresql://mlflow:$(POSTGRES_PASSWORD)@postgres.mlflow.svc.cluster.local:5432/mlflow"}
            - name: ADMIN_PASSWORD
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: admin-password}}
            - name: MLFLOW_FLASK_SERVER_SECRET_KEY
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: flask-secret-key}}
            - {name: MLFLOW_AUTH_CONFIG_PATH, value: /tmp/basic_auth.ini}
            - {name: AWS_ENDPOINT_URL, value: "http://s3.mlflow.svc.cluster.local:8333"}
            - {name: MLFLOW_S3_ENDPOINT_URL, value: "http://s3.mlflow.svc.cluster.local:8333"}
            - {name: AWS_DEFAULT_REGION, value: us-east-1}
            - name: AWS_ACCESS_KEY_ID
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: s3-access-key}}
            - name: AWS_SECRET_ACCESS_KEY
              valueFrom: {secretKeyRef: {name: mlflow-stack, key: s3-secret-key}}
          ports: [{containerPort: 5000, name: http}]
          readinessProbe:
            httpGet: {path: /health, port: 5000}
            periodSeconds: 10
          resources:
            requests: {cpu: "1", memory: 2Gi}
            limits: {memory: 4Gi}
