# The runtime_env of a sweep job for plain `ray job submit`, from the repository root:
#   RAY_AUTH_MODE=token RAY_AUTH_TOKEN=<token> ray job submit --address http://HEAD:8265 \
#       --runtime-env deploy/runtime_env.yaml -- lle-service sweep tune_configs/quickstart_sweep.yaml
# The project goes up as the working_dir (Ray skips what .gitignore and .rayignore list) and
# comes first on the job's PYTHONPATH; the Python environment is the cluster image's
# (deploy/Dockerfile: the pinned stack), so nothing is downloaded. On a cluster without that
# image, add the pins (Ray then installs them into a per-job virtualenv, downloading them):
#   pip: {packages: [...the lines of requirements.lock...], pip_check: false}
# (`lle-service submit --pip` does exactly that). Never put the Ray token in here.
working_dir: .
env_vars:
  PYTHONUNBUFFERED: "1"
  RAY_DISABLE_USAGE_STATS: "1"
