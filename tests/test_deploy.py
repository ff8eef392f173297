"""deploy/: every manifest passes the schema of what it is applied to (the vendored KubeRay CRDs,
Ray's cluster-launcher schema, Kubernetes' own schemas), the Docker build context renders from
its ignore file and holds what the Dockerfile copies, images are pinned, and the files agree
with the project (pins, sweep files, CLI commands, token authentication on)."""

from __future__ import annotations

import functools
import hashlib
import json
import os
import re
import shlex
import tomllib
from pathlib import Path

import jsonschema
import pytest
import yaml

from lle_service.config import Sweep, load_config

REPO = Path(__file__).resolve().parents[1]
DEPLOY = REPO / "deploy"
CRDS = DEPLOY / "kuberay" / "crds"
IMAGE_DIR = "/home/ray/lle-service"  # the project's folder in deploy/Dockerfile
KUBERNETES_VERSION = "1.33.0"  # the API version the plain manifests are checked against


def pyproject() -> dict:
    return tomllib.loads((REPO / "pyproject.toml").read_text())


def pin(name: str) -> str:
    """The version pyproject.toml pins for ``name`` (``name[extras]==X``), any extra."""
    deps = list(pyproject()["project"]["dependencies"])
    for extra in pyproject()["project"]["optional-dependencies"].values():
        deps += extra
    for dep in deps:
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


# --------------------------------------------------------------------------------------
# KubeRay: the manifests against the operator's CRDs
# --------------------------------------------------------------------------------------


@functools.lru_cache(maxsize=None)
def crd_schema(kind: str) -> dict:
    """The openAPIV3Schema of ray.io/v1 ``kind`` from the vendored CRD (1-2 MB of YAML:
    libyaml's loader)."""
    crd = yaml.load((CRDS / f"ray.io_{kind.lower()}s.yaml").read_text(), Loader=yaml.CSafeLoader)
    assert crd["spec"]["names"]["kind"] == kind
    (version,) = [v for v in crd["spec"]["versions"] if v["name"] == "v1"]
    return version["schema"]["openAPIV3Schema"]


def test_vendored_crds_are_the_upstream_files():
    sources = yaml.safe_load((CRDS / "SOURCES.yaml").read_text())
    assert sources["kuberay_version"] == "v1.6.2"
    for name, entry in sources["files"].items():
        data = (CRDS / name).read_bytes()
        assert hashlib.sha256(data).hexdigest() == entry["sha256"], name
        assert entry["url"].startswith("https://raw.githubusercontent.com/ray-project/kuberay/"
                                       "v1.6.2/"), entry["url"]


@functools.lru_cache(maxsize=None)
def crd_validator(kind: str):
    """A validator of ``kind``'s schema, built once (``jsonschema.validate`` would check
    the 1 MB schema itself on every call)."""
    schema = crd_schema(kind)
    return jsonschema.validators.validator_for(schema)(schema)


def validate_custom_resource(doc: dict) -> None:
    assert doc["apiVersion"] == "ray.io/v1"
    crd_validator(doc["kind"]).validate(doc)


def test_crd_schema_check_catches_what_kuberay_rejects():
    """The validation used below can fail: fields the operator does not know, wrong types,
    an auth mode outside the enum."""
    doc = load_yaml("kuberay/raycluster.yaml")
    validate_custom_resource(doc)
    for bad in ({"authOptions": {"mode": "password"}}, {"authOptions": {"secretName": 7}},
                {"enableInTreeAutoscaling": "yes"}):
        broken = {**doc, "spec": {**doc["spec"], **bad}}
        with pytest.raises(jsonschema.ValidationError):
            validate_custom_resource(broken)


def containers(pod_template: dict) -> list[dict]:
    return pod_template["spec"]["containers"]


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
    assert parsed.storage.startswith("s3://")  # shared by every node


def check_ray_cluster_spec(spec: dict) -> None:
    """Token auth the way KubeRay documents it (authOptions naming the Secret; the operator
    then sets RAY_AUTH_MODE / RAY_AUTH_TOKEN in every container, the autoscaler sidecar
    included), the project's image everywhere, the head without CPUs for trials."""
    assert spec["rayVersion"] == pin("ray")
    assert spec["authOptions"] == {"mode": "token", "secretName": "lle-service-ray-token"}
    assert spec["enableInTreeAutoscaling"] is True
    head = spec["headGroupSpec"]
    assert head["rayStartParams"]["num-cpus"] == "0"
    templates = [head["template"]] + [g["template"] for g in spec["workerGroupSpecs"]]
    for group in spec["workerGroupSpecs"]:
        assert group["minReplicas"] <= group["replicas"] <= group["maxReplicas"]
    for template in templates:
        assert template["spec"]["imagePullSecrets"] == [{"name": "lle-service-registry"}]
        for container in containers(template):
            assert_project_image(container["image"])
            names = {e["name"] for e in container.get("env", [])}
            # Set by hand these would shadow what KubeRay injects (it skips present ones).
            assert not names & {"RAY_AUTH_MODE", "RAY_AUTH_TOKEN"}, container["name"]
    ports = {p["name"]: p["containerPort"] for p in containers(head["template"])[0]["ports"]}
    assert ports["dashboard"] == 8265 and ports["gcs-server"] == 6379


def test_kuberay_raycluster_passes_the_crd():
    doc = load_yaml("kuberay/raycluster.yaml")
    validate_custom_resource(doc)
    check_ray_cluster_spec(doc["spec"])


def test_kuberay_rayjob_passes_the_crd():
    doc = load_yaml("kuberay/rayjob.yaml")
    validate_custom_resource(doc)
    spec = doc["spec"]
    assert_sweep_command(spec["entrypoint"])
    assert spec["shutdownAfterJobFinishes"] is True
    yaml.safe_load(spec["runtimeEnvYAML"])
    for container in containers(spec["submitterPodTemplate"]):
        assert_project_image(container["image"])
    check_ray_cluster_spec(spec["rayClusterSpec"])


def test_kuberay_token_secret_key_is_the_one_kuberay_reads():
    """KubeRay reads the token from the Secret's key `auth_token`: the documented command
    creates exactly that key."""
    for rel in ("kuberay/raycluster.yaml", "README.md"):
        text = (DEPLOY / rel).read_text()
        cmds = re.findall(r"kubectl create secret generic lle-service-ray-token[^\n]*\n?[^\n]*",
                          text)
        assert cmds, rel
        assert all("--from-literal=auth_token=" in c for c in cmds), cmds


# --------------------------------------------------------------------------------------
# Plain Kubernetes manifests (the MLflow stack)
# --------------------------------------------------------------------------------------


def test_mlflow_kubernetes_manifest_passes_kubernetes_schemas():
    import kubernetes_validate

    docs = [d for d in yaml.safe_load_all((DEPLOY / "mlflow" / "kubernetes.yaml").read_text())
            if d]
    kinds = {d["kind"] for d in docs}
    assert {"Deployment", "StatefulSet", "Service", "ConfigMap"} <= kinds
    for doc in docs:
        kubernetes_validate.validate(doc, KUBERNETES_VERSION, strict=True)
    bad = json.loads(json.dumps(next(d for d in docs if d["kind"] == "Deployment")))
    bad["spec"]["template"]["spec"]["containers"][0]["portz"] = []
    with pytest.raises(kubernetes_validate.ValidationError):
        kubernetes_validate.validate(bad, KUBERNETES_VERSION, strict=True)
    by_kind = {(d["kind"], d["metadata"]["name"]): d for d in docs}
    # What the KubeRay manifests' MLFLOW_TRACKING_URI names exists: service mlflow:5000.
    assert by_kind["Service", "mlflow"]["spec"]["ports"][0]["port"] == 5000
    server = by_kind["Deployment", "mlflow"]
    command = " ".join(containers(server["spec"]["template"])[0]["args"])
    assert "--app-name basic-auth" in command and "--artifacts-destination s3://" in command


# --------------------------------------------------------------------------------------
# Cluster launcher
# --------------------------------------------------------------------------------------


def test_cluster_launcher_yaml_passes_rays_schema():
    import ray.autoscaler

    config = load_yaml("cluster.yaml")
    schema = json.loads((Path(ray.autoscaler.__file__).parent / "ray-schema.json").read_text())
    jsonschema.validate(config, schema)
    from ray.autoscaler._private.util import prepare_config, validate_config

    validate_config(prepare_config(config))  # with the provider's defaults filled in
    with pytest.raises(jsonschema.ValidationError):
        jsonschema.validate({**config, "max_workers": "many"}, schema)
    assert_project_image(config["docker"]["image"])
    assert config["available_node_types"][config["head_node_type"]]["resources"] == {"CPU": 0}
    starts = config["head_start_ray_commands"] + config["worker_start_ray_commands"]
    assert all("RAY_AUTH_MODE=token" in c for c in starts if "ray start" in c)
    assert "--env RAY_AUTH_MODE=token" in config["docker"]["run_options"]
    assert config["file_mounts"]["~/.ray/auth_token"] == "~/.ray/auth_token"
    assert any("--head" in c and "--dashboard-host=127.0.0.1" in c
               for c in config["head_start_ray_commands"])


def test_the_launchers_autoscaler_finds_its_aws_dependencies():
    """The head's autoscaler imports boto3 for the AWS provider: the image installs the
    project's `aws` extra, which pins boto3 at the locked version, and with it installed
    Ray's AWS node provider imports."""
    aws = pyproject()["project"]["optional-dependencies"]["aws"]
    assert aws == [f"boto3=={locked('boto3')}"]
    assert 'pip install -c requirements.lock ".[aws]"' in (DEPLOY / "Dockerfile").read_text()
    import ray.autoscaler._private.aws.node_provider as aws_provider

    assert aws_provider.AWSNodeProvider


# --------------------------------------------------------------------------------------
# Docker images and their build context
# --------------------------------------------------------------------------------------


def dockerfile_copies(text: str) -> list[str]:
    """The sources of every COPY of a Dockerfile (without --from stages)."""
    sources = []
    for line in text.splitlines():
        if line.startswith("COPY ") and "--from" not in line:
            sources += shlex.split(line)[1:-1]
    return sources


def test_docker_build_context_renders_to_what_the_dockerfile_copies(tmp_path):
    from docker.utils.build import exclude_paths

    patterns = [line.strip() for line in (DEPLOY / "Dockerfile.dockerignore").read_text()
                .splitlines() if line.strip() and not line.startswith("#")]
    context = set(exclude_paths(str(REPO), patterns, dockerfile="deploy/Dockerfile"))
    copies = dockerfile_copies((DEPLOY / "Dockerfile").read_text())
    assert copies == ["pyproject.toml", "requirements.lock", "README.md", "lle_service",
                      "rllib_models", "tune_configs"]
    for source in copies:
        path = REPO / source
        wanted = ({source} if path.is_file() else
                  {p.relative_to(REPO).as_posix() for p in path.rglob("*") if p.is_file()
                   and "__pycache__" not in p.parts and not p.name.endswith(".pyc")})
        assert wanted and wanted <= context, (source, sorted(wanted - context)[:5])
    tops = {c.split("/")[0] for c in context}
    assert tops <= set(copies) | {"deploy"}, tops  # nothing else goes up: no .venv, tests
    assert not any(c.startswith("deploy/") and c != "deploy/Dockerfile" for c in context)


def test_dockerfile_installs_the_locked_stack_and_the_project():
    text = (DEPLOY / "Dockerfile").read_text()
    python = pyproject()["project"]["requires-python"]  # ">=3.11,<3.12"
    base = re.search(r"^FROM python:(\d+\.\d+)\.\d+-slim-\w+$", text, re.M)
    assert base and base.group(1) == "3.11" and "3.11" in python
    assert "sed -n 's/^torch==//p' requirements.lock" in text  # torch at the locked version
    assert f"WORKDIR {IMAGE_DIR}" in text
    assert f"lle-service:{expected_image_tag()}" in text  # the documented build command
    pip_pin = re.search(r'pip==([\d.]+)', (REPO / "Makefile").read_text()).group(1)
    assert f'"pip=={pip_pin}"' in text  # the same pip as `make setup`


IMAGE_REF = re.compile(r"^[\w.\-/]+(:[\w.\-]+)?(@sha256:[0-9a-f]{64})?$")


def image_refs() -> list[tuple[str, str]]:
    refs = []
    for path in sorted(DEPLOY.rglob("*")):
        if not path.is_file() or CRDS in path.parents:
            continue
        text = path.read_text()
        refs += [(path.name, m) for m in re.findall(r"^FROM (\S+)", text, re.M)]
        refs += [(path.name, m) for m in re.findall(r"^\s*-?\s*image: (\S+)", text, re.M)]
    return refs


def test_every_image_is_pinned_by_exact_version_or_digest():
    refs = image_refs()
    assert len(refs) >= 8, refs
    for where, ref in refs:
        assert IMAGE_REF.match(ref), (where, ref)
        name, _, tag = ref.split("@")[0].rpartition(":")
        assert name and tag, (where, ref)
        assert tag != "latest" and re.search(r"\d+\.\d+", tag), (where, ref)
        assert "minio" not in ref, (where, ref)  # no longer published (deploy/README.md)


def test_mlflow_recipes_sql_backend_s3_artifacts_and_a_login():
    compose = load_yaml("mlflow/docker-compose.yaml")
    server = compose["services"]["mlflow"]
    command = " ".join(server["command"])
    assert "mlflow server --app-name basic-auth" in command
    assert "--backend-store-uri" in command and "--serve-artifacts" in command
    assert "--artifacts-destination s3://mlflow-artifacts" in command
    assert server["environment"]["MLFLOW_S3_ENDPOINT_URL"] == "http://s3:8333"
    assert server["image"] == f"lle-mlflow:{locked('mlflow')}"
    dockerfile = (DEPLOY / "mlflow" / "Dockerfile").read_text()
    assert f'"mlflow[auth]=={locked("mlflow")}"' in dockerfile
    assert f'"boto3=={locked("boto3")}"' in dockerfile and "psycopg2-binary==" in dockerfile
    script = (DEPLOY / "mlflow" / "mlflow-server.sh").read_text()
    assert "--app-name basic-auth" in script and f"mlflow[auth]=={locked('mlflow')}" in script
    assert os.access(DEPLOY / "mlflow" / "mlflow-server.sh", os.X_OK)
    assert set(compose["services"]) == {"postgres", "s3", "mlflow"}


def test_no_open_bind_without_a_login_in_front():
    """`0.0.0.0` only where a login guards the server (MLflow's basic-auth app); Ray's
    dashboards stay on loopback or the pod network behind the token."""
    for path in DEPLOY.rglob("*"):
        if not path.is_file() or CRDS in path.parents:
            continue
        for number, line in enumerate(path.read_text().splitlines(), 1):
            if "0.0.0.0" in line:
                assert "--app-name basic-auth" in line, f"{path.name}:{number}: {line}"


def test_runtime_env_yaml_is_the_projects_working_dir():
    env = load_yaml("runtime_env.yaml")
    assert env["working_dir"] == "."
    assert "pip" not in env and "conda" not in env  # the image's stack, nothing downloaded
    assert all(isinstance(v, str) for v in env["env_vars"].values())
    assert not any("TOKEN" in k for k in env["env_vars"])


def test_nothing_turns_token_authentication_off():
    for path in list(DEPLOY.rglob("*")) + [REPO / "README.md"]:
        if path.is_file() and CRDS not in path.parents:
            text = path.read_text()
            assert not re.search(r"RAY_AUTH_MODE\s*[=:]\s*['\"]?disabled", text), path
            assert not re.search(r"mode:\s*disabled", text), path
