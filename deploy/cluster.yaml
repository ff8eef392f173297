# Ray cluster launcher config (AWS) for lle-service sweeps: every node runs the image of
# deploy/Dockerfile, token authentication stays on (RAY_AUTH_MODE=token, the token that
# `ray get-auth-token --generate` wrote to ~/.ray/auth_token on your machine is copied to
# every node). deploy/README.md has the commands:
#   ray up deploy/cluster.yaml
#   ray dashboard deploy/cluster.yaml        # forwards the head's 8265 to localhost:8265
#   lle-service submit tune_configs/paper_robosuite.yaml --address http://127.0.0.1:8265 \
#       --tracking-uri http://MLFLOW_HOST:5000 --storage s3://BUCKET/ray_results
#   ray down deploy/cluster.yaml
# The autoscaler runs on the head, inside the image's container, and starts the AWS workers
# through boto3: the image installs it (the project's `aws` extra, deploy/Dockerfile). It
# reaches the head's GCS with the same token (RAY_AUTH_MODE=token, ~/.ray/auth_token).
# The dashboard listens on the head's loopback only: reach it through `ray dashboard`'s SSH
# tunnel. Pulling the image from a private registry: deploy/README.md.
cluster_name: lle-service

max_workers: 16
upscaling_speed: 1.0
idle_timeout_minutes: 10

docker:
  image: ghcr.io/OWNER/lle-service:0.1.0-ray2.60.0   # docker build -f deploy/Dockerfile ...
  container_name: lle_service
  pull_before_run: true
  run_options:
    - --ulimit nofile=65536:65536
    - --env RAY_AUTH_MODE=token

provider:
  type: aws
  region: us-west-2
  availability_zone: us-west-2a,us-west-2b
  cache_stopped_nodes: false

auth:
  ssh_user: ubuntu

available_node_types:
  head:
    # The head runs the sweep's driver (Tune) and the job server, no trials.
    resources: {CPU: 0}
    node_config:
      InstanceType: m6i.xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 100}
  cpu_worker:
    # One trial per CPU by default (resources_per_trial.cpus: 1, num_env_runners: 0).
    min_workers: 0
    max_workers: 16
    resources: {}
    node_config:
      InstanceType: c6i.8xlarge
      BlockDeviceMappings:
        - DeviceName: /dev/sda1
          Ebs: {VolumeSize: 100}

head_node_type: head

# ~/.ray/auth_token of your machine (`ray get-auth-token --generate`) into every node's
# container, where Ray looks for it (~ is the container user's home with `docker:`).
file_mounts:
  ~/.ray/auth_token: ~/.ray/auth_token

cluster_synced_files: []
file_mounts_sync_continuously: false
rsync_exclude: [".git", ".venv", "**/__pycache__", "mlflow.db", "mlartifacts", "ray_results"]
rsync_filter: [".gitignore"]

initialization_commands: []
setup_commands: []
head_setup_commands: []
worker_setup_commands: []

head_start_ray_commands:
  - ray stop
  - >-
    RAY_AUTH_MODE=token ray start --head --port=6379 --dashboard-host=127.0.0.1
    --object-manager-port=8076 --autoscaling-config=~/ray_bootstrap_config.yaml
    --disable-usage-stats

worker_start_ray_commands:
  - ray stop
  - RAY_AUTH_MODE=token ray start --address=$RAY_HEAD_IP:6379 --object-manager-port=8076
