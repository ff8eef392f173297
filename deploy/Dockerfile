# The lle-service image: the pinned stack (pyproject.toml + requirements.lock) and the project,
# for every node of a Ray cluster (cluster launcher, KubeRay) and for `ray job submit`.
# Build from the repository root (the build context is what Dockerfile.dockerignore lets in):
#   docker build -f deploy/Dockerfile -t lle-service:0.1.0-ray2.60.0 \
#       --build-arg GIT_COMMIT=$(git rev-parse HEAD) .
# GPU nodes: --build-arg TORCH_INDEX=https://download.pytorch.org/whl/cu128 (a CUDA build of
# the same torch version; the pins stay the same).
# The base image is pinned by exact version tag; pin it by digest in your registry mirror
# (deploy/README.md, "Images": how to get the digest).
FROM python:3.11.14-slim-bookworm

ARG TORCH_INDEX=https://download.pytorch.org/whl/cpu
ENV PYTHONUNBUFFERED=1 \
    PIP_NO_CACHE_DIR=1 \
    PIP_DISABLE_PIP_VERSION_CHECK=1 \
    RAY_DISABLE_USAGE_STATS=1

# wget: KubeRay's health probes; rsync/openssh-client: the cluster launcher's file sync;
# libgl1/libglib2.0-0: imported by robosuite/mujoco even without rendering.
RUN apt-get update \
 && apt-get install -y --no-install-recommends wget rsync openssh-client libgl1 libglib2.0-0 \
 && rm -rf /var/lib/apt/lists/* \
 && useradd --create-home --uid 1000 --shell /bin/bash ray

WORKDIR /home/ray/lle-service
COPY pyproject.toml requirements.lock README.md ./
COPY lle_service ./lle_service
COPY rllib_models ./rllib_models
COPY tune_configs ./tune_configs
# The image has no .git: runs read their commit from this record (lle_service/provenance.py).
# Pass --build-arg GIT_COMMIT=$(git rev-parse HEAD); without it runs record "unknown".
ARG GIT_COMMIT=unknown
RUN printf '{"git_commit": "%s", "git_dirty": "unknown", "recorded_by": "docker build"}\n' \
      "${GIT_COMMIT}" > lle_service/_provenance.json

# torch from the CPU (or the chosen CUDA) index at the locked version, then the project with
# every dependency at its requirements.lock version (the `pip -c` install of `make setup`)
# and the `aws` extra: boto3, which the cluster launcher's autoscaler on the head imports
# to start AWS workers (without it no worker ever starts while the head has CPU: 0).
RUN pip install "pip==26.3" \
 && pip install --index-url "${TORCH_INDEX}" "torch==$(sed -n 's/^torch==//p' requirements.lock)" \
 && pip install -c requirements.lock ".[aws]" \
 && python -c "import boto3, ray.autoscaler._private.aws.node_provider" \
 && lle-service validate tune_configs/*.yaml

USER ray
ENV HOME=/home/ray
WORKDIR /home/ray
