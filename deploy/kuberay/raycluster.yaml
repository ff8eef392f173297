# A long-running KubeRay RayCluster for lle-service sweeps.
# Needs the KubeRay operator v1.6.0 or newer: token authentication is configured through
# spec.authOptions (mode: token, secretName: the Secret holding the token under the key
# `auth_token`), which is how KubeRay hands the token to every Ray container, to the
# autoscaler sidecar (enableInTreeAutoscaling) and to its own dashboard client; setting
# RAY_AUTH_MODE / RAY_AUTH_TOKEN by hand reaches neither of the last two.
# Checked against the v1.6.2 CRDs in deploy/kuberay/crds/ by tests/test_deploy.py.
#   kubectl create secret generic lle-service-ray-token \
#       --from-literal=auth_token="$(python -c 'import secrets; print(secrets.token_hex(32))')"
#   kubectl apply -f deploy/kuberay/raycluster.yaml
#   kubectl port-forward svc/lle-service-head-svc 8265:8265
#   lle-service submit tune_configs/paper_dexgym.yaml --address http://127.0.0.1:8265 \
#       --tracking-uri http://mlflow.mlflow.svc.cluster.local:5000 --storage s3://BUCKET/ray_results
# The dashboard listens on the pod network (KubeRay's default) behind the token: every
# request but the health checks needs `Authorization: Bearer <token>`.
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: lle-service
  labels:
    app.kubernetes.io/name: lle-service
spec:
  rayVersion: "2.60.0"
  authOptions:
    mode: token
    secretName: lle-service-ray-token
  enableInTreeAutoscaling: true
  autoscalerOptions:
    upscalingMode: Default
    idleTimeoutSeconds: 600
    resources:
      requests: {cpu: 500m, memory: 512Mi}
      limits: {cpu: 500m, memory: 512Mi}
  headGroupSpec:
    rayStartParams:
      num-cpus: "0"                 # the head runs the sweep driver and the job server only
      disable-usage-stats: "true"
    template:
      spec:
        imagePullSecrets: [{name: lle-service-registry}]   # deploy/README.md: private registry
        containers:
          - name: ray-head
            image: ghcr.io/OWNER/lle-service:0.1.0-ray2.60.0
            env: &ray-env
              - name: MLFLOW_TRACKING_URI
                value: http://mlflow.mlflow.svc.cluster.local:5000
              - name: MLFLOW_TRACKING_USERNAME
                valueFrom:
                  secretKeyRef: {name: lle-service-mlflow-client, key: username}
              - name: MLFLOW_TRACKING_PASSWORD
                valueFrom:
                  secretKeyRef: {name: lle-service-mlflow-client, key: password}
            # Tune's storage on S3: AWS_ACCESS_KEY_ID / AWS_SECRET_ACCESS_KEY (and
            # AWS_ENDPOINT_URL for an S3-compatible store); leave the Secret out on EKS
            # with IAM roles for service accounts.
            envFrom: &s3-env
              - secretRef: {name: lle-service-s3, optional: true}
            ports:
              - {containerPort: 6379, name: gcs-server}
              - {containerPort: 8265, name: dashboard}
              - {containerPort: 10001, name: client}
            resources:
              requests: {cpu: "2", memory: 8Gi}
              limits: {cpu: "2", memory: 8Gi}
  workerGroupSpecs:
    - groupName: cpu
      replicas: 2
      minReplicas: 0
      maxReplicas: 16
      rayStartParams: {}
      template:
        spec:
          imagePullSecrets: [{name: lle-service-registry}]
          containers:
            - name: ray-worker
              image: ghcr.io/OWNER/lle-service:0.1.0-ray2.60.0
              env: *ray-env
              envFrom: *s3-env
              resources:                # one trial per CPU (resources_per_trial.cpus: 1)
                requests: {cpu: "16", memory: 64Gi}
                limits: {cpu: "16", memory: 64Gi}
