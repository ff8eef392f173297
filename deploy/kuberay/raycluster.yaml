# A long-running KubeRay RayCluster for lle-service sweeps (KubeRay operator >= 1.1, ray.io/v1).
# Every pod runs the image of deploy/Dockerfile with token authentication on: RAY_AUTH_MODE=token
# and RAY_AUTH_TOKEN from the Secret `lle-service-ray-token` (deploy/README.md creates it).
#   kubectl apply -f deploy/kuberay/raycluster.yaml
#   kubectl port-forward svc/lle-service-head-svc 8265:8265
#   lle-service submit tune_configs/paper_dexgym.yaml --address http://127.0.0.1:8265 \
#       --tracking-uri http://mlflow.mlflow.svc.cluster.local:5000 --storage s3://BUCKET/ray_results
apiVersion: ray.io/v1
kind: RayCluster
metadata:
  name: lle-service
  labels:
    app.kubernetes.io/name: lle-service
spec:
  rayVersion: "2.60.0"
  enableInTreeAutoscaling: true
  headGroupSpec:
    rayStartParams:
      dashboard-host: "0.0.0.0"
      num-cpus: "0"                 # the head runs the sweep driver and the job server only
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
              - name: MLFLOW_TRACKING_URI
                value: http://mlflow.mlflow.svc.cluster.local:5000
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
          containers:
            - name: ray-worker
              image: ghcr.io/OWNER/lle-service:0.1.0-ray2.60.0
              env:
                - name: RAY_AUTH_MODE
                  value: token
                - name: RAY_AUTH_TOKEN
                  valueFrom:
                    secretKeyRef: {name: lle-service-ray-token, key: token}
                - name: MLFLOW_TRACKING_URI
                  value: http://mlflow.mlflow.svc.cluster.local:5000
              resources:                # one trial per CPU (resources_per_trial.cpus: 1)
                requests: {cpu: "16", memory: 64Gi}
                limits: {cpu: "16", memory: 64Gi}
