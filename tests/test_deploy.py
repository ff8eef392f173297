"""deploy/: the manifests parse, have their required fields, and agree with the project (pins in
pyproject.toml / requirements.lock, sweep files, CLI commands, token authentication on)."""

from __future__ import annotations

import json
import os
import re
import shlex
import tomllib
from pathlib import Path

import pytest
import yaml

from lle_service.config import Sweep, load_config

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
IMAGE_DIR = "/home/ray/lle-service"  # the project's folder in deploy/Dockerfile


def pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def pin(name: str) -> str:
    """The version pyproject.toml pins for ``name`` (``name[extras]==X``)."""
    for dep in pyproject()["project"]["dependencies"]:
        m = re.fullmatch(rf"{re.escape(name)}(\[[^\]]*\])?==([\w.]+)", dep.strip())
        if m:
            return m.group(2)
    raise AssertionError(f"pyproject.toml pins no {name}==")


def locked(name: str) -> str:
    for line in (REPO / "requirements.lock").read_text().splitlines():
        if line.lower().startswith(f"{name.lower()}=="):
            return line.split("==", 1)[1].strip()
    raise AssertionError(f"requirements.lock has no {name}")


def expected_image_tag() -> str:
    return f"{pyproject()['project']['version']}-ray{pin('ray')}"


def load_yaml(rel: str) -> dict:
    return yaml.safe_load((DEPLOY / rel).read_text())


def containers(pod_template: dict) -> list[dict]:
    return pod_template["spec"]["containers"]


def env_of(container: dict) -> dict[str, dict]:
    return {e["name"]: e for e in container.get("env", [])}


def assert_token_auth(container: dict) -> None:
    env = env_of(container)
    assert env["RAY_AUTH_MODE"]["value"] == "token", container["name"]
    ref = env["RAY_AUTH_TOKEN"]["valueFrom"]["secretKeyRef"]
    assert ref == {"name": "lle-service-ray-token", "key": "token"}, container["name"]


def assert_project_image(image: str) -> None:
    repo, tag = image.rsplit(":", 1)
    assert repo.endswith("/lle-service"), image
    assert tag == expected_image_tag(), f"{image}: tag must be {expected_image_tag()}"


def assert_sweep_command(command: str) -> None:
    """``lle-service sweep FILE ...``: a real subcommand, a shipped sweep file that validates."""
    from lle_service.cli import build_parser

    args = shlex.split(command)
    assert args[:2] == ["lle-service", "sweep"], command
    path = args[2]
    if path.startswith(IMAGE_DIR + "/"):
        path = path[len(IMAGE_DIR) + 1:]
    sweep = load_config(REPO / path)
    assert isinstance(sweep, Sweep), path
    parsed = build_parser("sweep").parse_args(args[1:])  # flags exist
    assert parsed.command == "sweep"


def test_pins_are_consistent():
    assert pin("ray") == locked("ray")
    assert pin("torch") == locked("torch")
    assert locked("mlflow").startswith("3.")


def test_dockerfile_installs_the_locked_stack_and_the_project():
    text = (DEPLOY / "Dockerfile").read_text()
    python = pyproject()["project"]["requires-python"]  # ">=3.11,<3.12"
    base = re.search(r"^FROM python:(\d+\.\d+)-slim", text, re.M)
    assert base and base.group(1) == "3.11" and "3.11" in python
    assert "COPY pyproject.toml requirements.lock" in text
    assert "pip install -c requirements.lock ." in text
    assert "sed -n 's/^torch==//p' requirements.lock" in text  # torch at the locked version
    for folder in ("lle_service", "rllib_models", "tune_configs"):
        assert f"COPY {folder} ./{folder}" in text
    assert f"WORKDIR {IMAGE_DIR}" in text
    assert "wget" in text  # KubeRay's probes
    assert f"lle-service:{expected_image_tag()}" in text  # the documented build command
    pip_pin = re.search(r'pip==([\d.]+)', (REPO / "Makefile").read_text()).group(1)
    assert f'"pip=={pip_pin}"' in text  # the same pip as `make setup`


def test_cluster_launcher_yaml_passes_rays_schema():
    import jsonschema
    import ray.autoscaler

    config = load_yaml("cluster.yaml")
    schema = json.loads((Path(ray.autoscaler.__file__).parent / "ray-schema.json").read_text())
    jsonschema.validate(config, schema)
    from ray.autoscaler._private.util import prepare_config, validate_config

    validate_config(prepare_config(config))  # with the provider's defaults filled in
    assert_project_image(config["docker"]["image"])
    assert config["head_node_type"] in config["available_node_types"]
    starts = config["head_start_ray_commands"] + config["worker_start_ray_commands"]
    assert all("RAY_AUTH_MODE=token" in c for c in starts if "ray start" in c)
    assert "--env RAY_AUTH_MODE=token" in config["docker"]["run_options"]
    assert config["file_mounts"]["~/.ray/auth_token"] == "~/.ray/auth_token"
    assert any("--head" in c and "--port=6379" in c for c in config["head_start_ray_commands"])


def _check_ray_cluster_spec(spec: dict) -> None:
    assert spec["rayVersion"] == pin("ray")
    head = spec["headGroupSpec"]
    assert head["rayStartParams"]["dashboard-host"] == "0.0.0.0"
    groups = [head["template"]] + [g["template"] for g in spec["workerGroupSpecs"]]
    for group in spec["workerGroupSpecs"]:
        assert {"groupName", "replicas", "minReplicas", "maxReplicas", "rayStartParams",
                "template"} <= set(group)
        assert group["minReplicas"] <= group["replicas"] <= group["maxReplicas"]
    for template in groups:
        for container in containers(template):
            assert_project_image(container["image"])
            assert_token_auth(container)
            assert container["resources"]["requests"]["cpu"]
    ports = {p["name"]: p["containerPort"] for p in containers(head["template"])[0]["ports"]}
    assert ports["dashboard"] == 8265 and ports["gcs-server"] == 6379


def test_kuberay_raycluster():
    doc = load_yaml("kuberay/raycluster.yaml")
    assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == "RayCluster"
    assert doc["metadata"]["name"]
    _check_ray_cluster_spec(doc["spec"])


def test_kuberay_rayjob():
    doc = load_yaml("kuberay/rayjob.yaml")
    assert doc["apiVersion"] == "ray.io/v1" and doc["kind"] == "RayJob"
    spec = doc["spec"]
    assert_sweep_command(spec["entrypoint"])
    assert spec["shutdownAfterJobFinishes"] is True
    assert spec["submissionMode"] in ("K8sJobMode", "HTTPMode", "SidecarMode")
    yaml.safe_load(spec["runtimeEnvYAML"])
    for container in containers(spec["submitterPodTemplate"]):
        assert_project_image(container["image"])
        assert_token_auth(container)
    _check_ray_cluster_spec(spec["rayClusterSpec"])


def test_runtime_env_yaml_is_the_projects_working_dir():
    env = load_yaml("runtime_env.yaml")
    assert env["working_dir"] == "."
    assert "pip" not in env and "conda" not in env  # the image's stack, nothing downloaded
    assert all(isinstance(v, str) for v in env["env_vars"].values())
    assert not any("TOKEN" in k for k in env["env_vars"])


def test_mlflow_recipe_sql_backend_and_artifact_store():
    compose = load_yaml("mlflow/docker-compose.yaml")
    server = compose["services"]["mlflow"]
    command = server["command"]
    assert command[:2] == ["mlflow", "server"]
    flags = dict(c.split("=", 1) for c in command[2:] if "=" in c)
    assert flags["--backend-store-uri"].startswith("postgresql://")
    assert flags["--artifacts-destination"].startswith("s3://")
    assert "--serve-artifacts" in command
    assert "postgres" in compose["services"] and "minio" in compose["services"]
    assert server["environment"]["MLFLOW_S3_ENDPOINT_URL"].startswith("http://minio:")
    assert server["image"] == f"lle-mlflow:{locked('mlflow')}"
    dockerfile = (DEPLOY / "mlflow" / "Dockerfile").read_text()
    assert f'"mlflow=={locked("mlflow")}"' in dockerfile
    assert "psycopg2-binary==" in dockerfile and "boto3==" in dockerfile
    script = (DEPLOY / "mlflow" / "mlflow-server.sh").read_text()
    assert "--backend-store-uri" in script and "--artifacts-destination" in script
    assert f"mlflow=={locked('mlflow')}" in script
    assert os.access(DEPLOY / "mlflow" / "mlflow-server.sh", os.X_OK)


def test_nothing_turns_token_authentication_off():
    for path in list(DEPLOY.rglob("*")) + [REPO / "README.md"]:
        if path.is_file():
            text = path.read_text()
            assert not re.search(r"RAY_AUTH_MODE\s*[=:]\s*['\"]?disabled", text), path


@pytest.mark.parametrize("doc", ["README.md"])
def test_deploy_readme_documents_the_commands(doc):
    text = (DEPLOY / doc).read_text()
    for needle in ("ray get-auth-token", "RAY_AUTH_TOKEN", "RAY_AUTH_TOKEN_PATH",
                   "~/.ray/auth_token", "Authorization: Bearer", "lle-service submit",
                   "ray job submit", "ray up deploy/cluster.yaml",
                   "kubectl apply -f deploy/kuberay/raycluster.yaml",
                   "kubectl apply -f deploy/kuberay/rayjob.yaml",
                   "docker build -f deploy/Dockerfile",
                   "docker compose -f deploy/mlflow/docker-compose.yaml"):
        assert needle in text, needle
