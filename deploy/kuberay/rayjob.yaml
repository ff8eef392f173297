# A KubeRay RayJob: brings up a cluster like raycluster.yaml, runs one sweep as its entrypoint,
# and deletes the cluster when the sweep ends. The sweep files come with the image
# (/home/ray/lle-service/tune_configs); checkpoints go to shared storage, so a new RayJob
# with `--resume` appended continues an interrupted sweep.
# Needs the KubeRay operator v1.6.0 or newer (rayClusterSpec.authOptions.secretName): with
# token auth configured there, KubeRay also gives the token to the submitter pod and to
# its own job-status client, so the job's status checks pass the token check.
# Checked against the v1.6.2 CRDs in deploy/kuberay/crds/ by tests/test_deploy.py.
#   kubectl apply -f deploy/kuberay/rayjob.yaml
#   kubectl logs -f job/lle-paper-robosuite      # the submitter pod follows the sweep's logs
apiVersion: ray.io/v1
kind: RayJob
metadata:
  name: lle-paper-robosuite
  labels:
    app.kubernetes.io/name: lle-service
spec:
  entrypoint: >-
    lle-service sweep /home/ray/lle-service/tune_configs/paper_robosuite.yaml
    --tracking-uri http://mlflow.mlflow.svc.cluster.local:5000
    --storage s3://BUCKET/ray_results
  runtimeEnvYAML: |
    env_vars:
      PYTHONUNBUFFERED: "1"
  shutdownAfterJobFinishes: true
  ttlSecondsAfterFinished: 3600
  submissionMode: K8sJobMode
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      imagePullSecrets: [{name: lle-service-registry}]
      containers:
        - name: ray-job-submitter
          image: ghcr.io/OWNER/lle-service:0.1.0-ray2.60.0
  rayClusterSpec:
    rayVersion: "2.60.0"
    authOptions:
      mode: token
      secretName: lle-service-ray-token
    enableInTreeAutoscaling: true
    autoscalerOptions:
      upscalingMode: Default
      idleTimeoutSeconds: 300
      resources:
        requests: {cpu: 500m, memory: 512Mi}
        limits: {cpu: 500m, memory: 512Mi}
    headGroupSpec:
      rayStartParams:
        num-cpus: "0"
        disable-usage-stats: "true"
      template:
        spec:
          imagePullSecrets: [{name: lle-service-registry}]
          containers:
            - name: ray-head
              image: ghcr.io/OWNER/lle-service:0.1.0-ray2.60.0
              env: &ray-env
                - name: MLFLOW_TRACKING_USERNAME
                  valueFrom:
                    secretKeyRef: {name: lle-service-mlflow-client, key: username}
                - name: MLFLOW_TRACKING_PASSWORD
                  valueFrom:
                    secretKeyRef: {name: lle-service-mlflow-client, key: password}
              envFrom: &s3-env
                - secretRef: {name: lle-service-s3, optional: true}
              ports:
                - {containerPort: 6379, name: gcs-server}
                - {containerPort: 8265, name: dashboard}
              resources:
                requests: {cpu: "2", memory: 8Gi}
                limits: {cpu: "2", memory: 8Gi}
    workerGroupSpecs:
      - groupName: cpu
        replicas: 4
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
                resources:
                  requests: {cpu: "16", memory: 64Gi}
                  limits: {cpu: "16", memory: 64Gi}
