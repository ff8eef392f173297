# A KubeRay RayJob: brings up a cluster like raycluster.yaml, runs one sweep as its entrypoint,
# and deletes the cluster when the sweep ends. The sweep files come with the image
# (/home/ray/lle-service/tune_configs); checkpoints go to shared storage, so a new RayJob
# with `--resume` appended continues an interrupted sweep.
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
  # The submitter pod runs `ray job submit` against the head: it needs the token too.
  submitterPodTemplate:
    spec:
      restartPolicy: Never
      containers:
        - name: ray-job-submitter
          image: ghcr.io/OWNER/lle-service:0.1.0-ray2.60.0
          env:
            - name: RAY_AUTH_MODE
              value: token
            - name: RAY_AUTH_TOKEN
              valueFrom:
                secretKeyRef: {name: lle-service-ray-token, key: token}
  rayClusterSpec:
    rayVersion: "2.60.0"
    enableInTreeAutoscaling: true
    headGroupSpec:
      rayStartParams:
        dashboard-host: "0.0.0.0"
        num-cpus: "0"
        disable-usage-stats: "true"
      template:
        spec:
          containers:
            - name: ray-head
              image: ghcr.io/OWNER/lle-service:0.1.0-ray2.60.0
              env:
                - name: RAY_AUTH_MODE
                  value: token
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef: {name: lle-service-ray-token, key: token}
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
            containers:
              - name: ray-worker
                image: ghcr.io/OWNER/lle-service:0.1.0-ray2.60.0
                env:
                  - name: RAY_AUTH_MODE
                    value: token
                  - name: RAY_AUTH_TOKEN
                    valueFrom:
                      secretKeyRef: {name: lle-service-ray-token, key: token}
                resources:
                  requests: {cpu: "16", memory: 64Gi}
                  limits: {cpu: "16", memory: 64Gi}
