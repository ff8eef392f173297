"""Methods from installed packages (docs/extending.md "Add a method"): the example plugin
(examples/inverse_dynamics, installed editable by the Makefile's test install) is listed,
validated, trains the encoder it reads through its own optimizer, and runs in a sweep whose
report compares it with sac_lle; broken plugins, installed for real with pip into a folder on
PYTHONPATH, are one line each and break nothing else."""

from __future__ import annotations

import csv
import json
import os
import re
import subprocess
import sys
import textwrap
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from mlflow.tracking import MlflowClient

from lle_service.builder import model_config_for
from lle_service.config import ConfigError, Experiment, Sweep, parse_config
from lle_service.config.methods import get_method, method_package
from rllib_models.second_encoder_module import SecondEncoderRLModule
from rllib_models.sac_module import SACBackboneRLModule
from rllib_models.sac_update import (
    SACCounters,
    SACHyperparameters,
    SACOptimizers,
    make_adam,
    sac_update,
)

REPO = Path(__file__).resolve().parents[1]
TINY = {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16], "critic_hidden": [16],
        "auxiliary": {"hidden": 16}}
OBS_DIM, ACTION_DIM, BATCH = 3, 1, 32


def run_cli(*args: str, cwd: Path, pythonpath: Path | None = None, timeout: int = 300):
    env = {**os.environ, "RAY_DISABLE_USAGE_STATS": "1"}
    if pythonpath is not None:
        env["PYTHONPATH"] = os.pathsep.join([str(pythonpath), env.get("PYTHONPATH", "")])
    return subprocess.run([sys.executable, "-m", "lle_service.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=timeout)


def experiment(method: str, **options) -> Experiment:
    return Experiment.model_validate({
        "env": "Pendulum-v1", "method": method, "method_options": options, "sac": TINY,
        "lle": {"token_size": 4}, "stop": {"env_steps": 6000}})


def make_module(method: str, *, inference_only: bool = False, **options):
    spaces = (gym.spaces.Box(-np.inf, np.inf, (OBS_DIM,), np.float32),
              gym.spaces.Box(-1.0, 1.0, (ACTION_DIM,), np.float32))
    cls = SecondEncoderRLModule if get_method(method).second_encoder_fusion else SACBackboneRLModule
    torch.manual_seed(0)
    module = cls(observation_space=spaces[0], action_space=spaces[1],
                 inference_only=inference_only,
                 model_config=model_config_for(experiment(method, **options)))
    if not inference_only:
        module.make_target_networks()
    return module


def batch() -> dict[str, torch.Tensor]:
    g = torch.Generator().manual_seed(0)
    obs = torch.randn(BATCH, OBS_DIM, generator=g)
    actions = torch.rand(BATCH, ACTION_DIM, generator=g) * 2 - 1
    return {"obs": obs, "actions": actions, "rewards": torch.randn(BATCH, generator=g),
            "next_obs": obs + 0.1 * actions, "terminateds": torch.zeros(BATCH)}


def grads(params) -> list[bool]:
    return [p.grad is not None and bool(p.grad.abs().sum() > 0) for p in params]


# ---- the example plugin: listed, validated ----------------------------------------------


def test_the_example_methods_are_listed_with_their_package_and_options():
    res = run_cli("methods", "--json", cwd=REPO)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    rows = {r["name"]: r for r in json.loads(res.stdout)}
    assert rows["sac_inverse"]["package"] == "lle-inverse-dynamics"
    assert rows["sac_inverse"]["loss"] == "lle_inverse_dynamics.loss:InverseDynamicsLoss"
    assert set(rows["sac_inverse"]["options"]) == {"lr", "detach_next"}
    assert rows["sac_inverse_fused"]["second_encoder_fusion"] == "self_attention"
    assert rows["sac"]["package"] == "lle-service" and rows["sac"]["options"] == {}
    assert rows["sac_spr"]["options"]["target_tau"]["default"] == 0.01
    text = run_cli("methods", cwd=REPO).stdout
    assert any(line.split()[:2] == ["sac_inverse", "lle-inverse-dynamics"]
               for line in text.splitlines())
    assert "method_options.detach_next: bool = False" in text


def test_method_options_are_validated_like_every_field():
    assert method_package("sac_inverse") == "lle-inverse-dynamics"
    assert experiment("sac_inverse").method_options == {"lr": None, "detach_next": False}
    base = {"env": "Pendulum-v1", "method": "sac_inverse", "stop": {"env_steps": 6000}}
    with pytest.raises(ConfigError) as info:
        parse_config({**base, "method_options": {"lr": -1.0, "detach": True}})
    assert info.value.errors == [
        "<config>: method_options.lr: Input should be greater than 0 (got -1.0)",
        "<config>: method_options.detach: Extra inputs are not permitted (got True)"]
    with pytest.raises(ConfigError) as info:  # the plugin's model allows inf; ours does not
        parse_config({**base, "method_options": {"lr": float("inf")}})
    assert info.value.errors == ["<config>: method_options.lr: Input should be a finite "
                                 "number (got inf)"]
    # A sweep gives each method its own options; a wrong one is reported under its name.
    sweep = {"name": "s", "base": {**base, "method": "sac"},
             "grid": {"method": ["sac", "sac_inverse"]}}
    ok = parse_config({**sweep, "method_options": {"sac_inverse": {"lr": 0.01}}})
    assert isinstance(ok, Sweep)
    assert [(e.method, e.method_options.get("lr")) for e in ok.expand()] == [
        ("sac", None), ("sac_inverse", 0.01)]
    with pytest.raises(ConfigError) as info:
        parse_config({**sweep, "method_options": {"sac_inverse": {"lr": "fast"}}})
    assert info.value.errors == ["<config>: method_options.sac_inverse.lr: Input should be a "
                                 "valid number, unable to parse string as a number (got "
                                 "'fast')"]


# ---- the example's loss on the shared backbone -------------------------------------------


def test_own_learning_rate_gives_its_own_optimizer_and_the_encoder_the_loss_gradient():
    module = make_module("sac_inverse", lr=0.01)
    aux = module.auxiliary
    assert aux.lr == 0.01 and aux.options.lr == 0.01 and aux.origin == (
        "lle-inverse-dynamics:sac_inverse")
    critic_ids = {id(p) for p in module.critic_parameters()}
    own = module.auxiliary_parameters()
    assert own and not critic_ids & {id(p) for p in own}
    assert {id(p) for p in module.encoder.parameters()} <= critic_ids

    b = batch()
    loss, metrics = aux(module=module, z=module.encoder(b["obs"]), **b)
    assert loss.ndim == 0 and set(metrics) == {"inverse_abs_error"}
    # The loss written again in numpy from the inverse model's weights: a_hat =
    # tanh(W2 relu(W1 [z ; z'] + b1) + b2), the MSE over batch and action dims, and the
    # mean absolute error beside it.
    with torch.no_grad():
        zz = torch.cat([module.encoder(b["obs"]), module.encoder(b["next_obs"])], -1).numpy()
    (w1, b1), (w2, b2) = ((aux.model[i].weight.detach().numpy(),
                           aux.model[i].bias.detach().numpy()) for i in (0, 2))
    residual = np.tanh(np.maximum(zz @ w1.T + b1, 0.0) @ w2.T + b2) - b["actions"].numpy()
    expected_mse, expected_mae = np.mean(residual ** 2), np.mean(np.abs(residual))
    assert expected_mse > 1e-3  # an untrained inverse model: far from a zero loss
    assert loss.item() == pytest.approx(expected_mse, rel=1e-5)
    assert metrics["inverse_abs_error"].item() == pytest.approx(expected_mae, rel=1e-5)
    loss.backward()
    assert all(grads(module.encoder.parameters())) and all(grads(own))
    assert not any(grads(module.actor.parameters()))

    module.zero_grad(set_to_none=True)
    optimizers = SACOptimizers(critic=make_adam(module.critic_parameters(), 1e-3),
                               actor=make_adam(module.actor_parameters(), 1e-3),
                               alpha=make_adam([module.log_alpha], 1e-3),
                               auxiliary=make_adam(own, aux.lr))
    before = [p.detach().clone() for p in own]
    hp = SACHyperparameters(gamma=0.99, tau=0.005, policy_frequency=1,
                            target_network_frequency=1, target_entropy=-1.0,
                            autotune_alpha=True)
    stats = sac_update(module, optimizers, hp, SACCounters(), *b.values())
    assert {"aux/sac_inverse", "aux/inverse_abs_error"} <= set(stats)
    # What is logged is the loss of the weights before this update's steps.
    assert float(stats["aux/sac_inverse"]) == pytest.approx(expected_mse, rel=1e-5)
    assert float(stats["aux/inverse_abs_error"]) == pytest.approx(expected_mae, rel=1e-5)
    assert all(not torch.equal(a, p) for a, p in zip(before, own))  # its optimizer stepped


def test_a_second_encoder_is_trained_by_the_loss_only_and_fused_for_the_heads():
    module = make_module("sac_inverse_fused")
    b = batch()
    features, z_2 = module.update_features(b["obs"])
    assert features.shape == (BATCH, 2 * TINY["feature_dim"]) and z_2.shape == (BATCH, 8)
    # The critic loss reaches the reward encoder and the fusion, never the second encoder.
    q1, _ = module.q_values(features, b["actions"])
    q1.sum().backward()
    assert all(grads(module.encoder.parameters())) and all(grads(module.fusion.parameters()))
    assert not any(grads(module.second_encoder.parameters()))
    module.zero_grad(set_to_none=True)
    # The method's loss, on z = z_2, reaches the second encoder only.
    loss, _ = module.auxiliary(module=module, z=module.auxiliary_input(features, z_2), **b)
    loss.backward()
    assert all(grads(module.second_encoder.parameters()))
    assert not any(grads(module.encoder.parameters()))
    # Trained with the critic optimizer here (no lr), Polyak-copied fusion, learner-only loss.
    critic_ids = {id(p) for p in module.critic_parameters()}
    assert {id(p) for p in module.second_encoder.parameters()} <= critic_ids
    assert hasattr(module, "target_fusion") and hasattr(module, "target_encoder")
    inference = make_module("sac_inverse_fused", inference_only=True)
    names = {name.split(".")[0] for name, _ in inference.named_parameters()}
    assert names == {"encoder", "second_encoder", "fusion", "actor"}
    assert set(module.get_state(inference_only=True)) == set(inference.state_dict())


# ---- a cluster job installs the plugin -----------------------------------------------------


def test_submit_hands_plugins_to_the_job_runtime_env(tmp_path):
    from lle_service.orchestration import jobs

    wheel = tmp_path / "lle_inverse_dynamics-0.1.0-py3-none-any.whl"
    wheel.write_bytes(b"PK")  # where it is decides, not what is in it
    packages, wheels = jobs.plugin_packages(["lle-inverse-dynamics==0.1.0", str(wheel)])
    assert (packages, wheels) == (["lle-inverse-dynamics==0.1.0"], [str(wheel)])
    env = jobs.runtime_env(str(tmp_path), pip=False, packages=packages, wheels=wheels)
    assert env["pip"] == {"packages": ["lle-inverse-dynamics==0.1.0"], "pip_check": False}
    assert env["py_modules"] == [str(wheel)]
    assert "pip" not in jobs.runtime_env(str(tmp_path), pip=False)
    with_lock = jobs.runtime_env(str(tmp_path), pip=True, packages=packages)["pip"]["packages"]
    assert with_lock[-1] == "lle-inverse-dynamics==0.1.0" and len(with_lock) > 1

    # A local folder is refused with one line, before any cluster is contacted (nothing
    # listens on port 9).
    res = run_cli("submit", "examples/inverse_dynamics/pendulum_sweep.yaml", "--address",
                  "http://127.0.0.1:9", "--pip-package", "examples/inverse_dynamics", cwd=REPO)
    assert res.returncode == 2, res.stderr
    assert res.stderr.strip().splitlines() == [
        "--pip-package examples/inverse_dynamics: a local folder or file is not on the "
        "cluster; build a wheel (pip wheel --no-deps examples/inverse_dynamics -w dist) and "
        "pass the .whl, or a requirement from an index the cluster reaches (name==version, "
        "git+https://...)"]
    with pytest.raises(ConfigError, match="no such wheel file"):
        jobs.plugin_packages([str(tmp_path / "missing.whl")])
    with pytest.raises(ConfigError, match="carries credentials"):
        jobs.plugin_packages(["git+https://user:secret@example.org/pkg.git"])


# ---- broken plugins, installed for real ---------------------------------------------------

def pyproject(package: str, methods: dict[str, str]) -> str:
    """The pyproject.toml of a one-package distribution (its name: the package's, with
    dashes) that registers ``methods`` (name -> "module:ATTRIBUTE") as method plugins."""
    entry_points = "".join(f'{name} = "{target}"\n' for name, target in methods.items())
    return (f'[build-system]\nrequires = ["setuptools>=77"]\n'
            f'build-backend = "setuptools.build_meta"\n'
            f'[project]\nname = "{package.replace("_", "-")}"\nversion = "0.0.1"\n'
            f'[project.entry-points."lle_service.methods"]\n{entry_points}'
            f'[tool.setuptools]\npackages = ["{package}"]\n')


BROKEN = {
    "lle_broken_methods": {
        "pyproject.toml": pyproject("lle_broken_methods", {
            "broken_import": "lle_broken_methods.needs_missing:SPEC",
            "wrong_type": "lle_broken_methods:NOT_A_SPEC",
            "sac_spr": "lle_broken_methods:GOOD",
            "dup_method": "lle_broken_methods:GOOD",
            "nan_loss": "lle_broken_methods:NAN",
            "vector_loss": "lle_broken_methods:VECTOR",
            "missing_loss": "lle_broken_methods:MISSING",
            "own_fusion": "lle_broken_methods:OWN_FUSION"}),
        "lle_broken_methods/__init__.py": """
            from lle_service.config.methods import MethodSpec
            NOT_A_SPEC = {"description": "a dict"}
            GOOD = MethodSpec(description="a spec other plugins clash with")
            NAN = MethodSpec(description="nan", loss="lle_broken_methods.losses:NaNLoss")
            VECTOR = MethodSpec(description="vector", loss="lle_broken_methods.losses:VectorLoss")
            MISSING = MethodSpec(description="missing", loss="lle_broken_methods.losses:Gone")
            OWN_FUSION = MethodSpec(description="a working method with its own fusion",
                                    loss="lle_broken_methods.losses:SquareLoss",
                                    second_encoder_fusion="lle_broken_methods.losses:Swap")
            """,
        "lle_broken_methods/needs_missing.py": """
            import a_library_nobody_installed  # noqa: F401
            """,
        "lle_broken_methods/losses.py": """
            import torch
            from rllib_models.aux_losses import AuxiliaryLoss

            class NaNLoss(AuxiliaryLoss):
                def forward(self, *, z, **batch):
                    return z.sum() * float("nan"), {}

            class VectorLoss(AuxiliaryLoss):
                def forward(self, *, z, **batch):
                    return z.pow(2).mean(-1), {}

            class SquareLoss(AuxiliaryLoss):
                def forward(self, *, z, **batch):
                    return z.pow(2).mean(), {}

            class Swap(torch.nn.Module):  # [z_rew ; z_2] -> [z_2 ; z_rew] * a learned scale
                def __init__(self, num_features):
                    super().__init__()
                    self.half, self.scale = num_features // 2, torch.nn.Parameter(torch.ones(()))

                def forward(self, f_cat):
                    return self.scale * f_cat.roll(self.half, dims=-1)
            """,
    },
    "lle_broken_dup": {
        "pyproject.toml": pyproject("lle_broken_dup", {"dup_method": "lle_broken_dup:SPEC"}),
        "lle_broken_dup/__init__.py": """
            from lle_service.config.methods import MethodSpec
            SPEC = MethodSpec(description="the second package registering dup_method")
            """,
    },
}


@pytest.fixture(scope="module")
def broken(tmp_path_factory) -> Path:
    """A folder holding the broken packages, installed by pip (--target), for PYTHONPATH."""
    root = tmp_path_factory.mktemp("broken-plugins")
    for package, files in BROKEN.items():
        for name, text in files.items():
            path = root / "src" / package / name
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(textwrap.dedent(text).lstrip())
    target = root / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--no-build-isolation", "--target", str(target),
                    *(str(root / "src" / p) for p in BROKEN)], check=True, timeout=300)
    return target


def write_experiment(folder: Path, method: str, **extra) -> Path:
    path = folder / f"{method}.yaml"
    path.write_text(json.dumps({
        "env": "Pendulum-v1", "method": method, "sac": TINY,
        "protocol": {"preset": "default", "learning_starts": 64, "batch_size": 32},
        "stop": {"env_steps": 128}, "eval": {"at_end": False},
        "tracking": {"experiment": "broken-plugins", "log_every_env_steps": 64,
                     "log_checkpoint": False}, **extra}))
    return path


def test_broken_plugins_are_one_line_each_and_break_nothing_else(broken, tmp_path):
    res = run_cli("methods", cwd=tmp_path, pythonpath=broken)
    assert res.returncode == 1
    listed = {line.split()[0] for line in res.stdout.splitlines()[2:] if not line[0].isspace()}
    assert {"sac", "sac_spr", "sac_inverse", "nan_loss", "missing_loss", "own_fusion"} <= listed
    assert not {"broken_import", "wrong_type", "dup_method"} & listed
    errors = sorted(res.stderr.strip().splitlines())
    assert len(errors) == 4, errors
    by_name = {name: [e for e in errors if re.search(rf"[:']{name}\b", e)] for name in (
        "broken_import", "wrong_type", "sac_spr", "dup_method")}
    assert all(len(found) == 1 for found in by_name.values()), by_name
    assert "lle-broken-methods:broken_import" in by_name["broken_import"][0]
    assert "failed to load: ModuleNotFoundError: No module named " \
           "'a_library_nobody_installed'" in by_name["broken_import"][0]
    assert "is a dict, not an lle_service.config.methods.MethodSpec" in by_name["wrong_type"][0]
    assert "registers method 'sac_spr', which is built in" in by_name["sac_spr"][0]
    assert ("lle-broken-dup:dup_method" in by_name["dup_method"][0]
            and "lle-broken-methods:dup_method" in by_name["dup_method"][0])

    files = [write_experiment(tmp_path, m) for m in (
        "sac", "sac_spr", "sac_inverse", "broken_import", "wrong_type", "dup_method",
        "not_installed")]
    res = run_cli("validate", *map(str, files), cwd=tmp_path, pythonpath=broken)
    assert res.returncode == 1
    assert [line.split(":")[0] for line in res.stdout.splitlines()] == [
        f"OK {tmp_path}/{m}.yaml" for m in ("sac", "sac_spr", "sac_inverse")]
    problems = [line for line in res.stderr.splitlines() if line.startswith("  ")]
    assert len(problems) == 4 and all(": method: " in line for line in problems), problems
    assert "plugin lle-broken-methods:broken_import" in problems[0]
    assert "plugin lle-broken-methods:wrong_type" in problems[1]
    assert "registered by several plugins" in problems[2]
    assert "unknown method 'not_installed'; allowed: " in problems[3]
    assert "nan_loss" in problems[3] and "sac_inverse" in problems[3]
    assert "Traceback" not in res.stderr

    # A loss class that is not there: one line before Ray starts.
    res = run_cli("train", str(write_experiment(tmp_path, "missing_loss")), "--no-tracking",
                  cwd=tmp_path, pythonpath=broken)
    assert res.returncode == 2 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.strip() == (
        "method missing_loss (plugin lle-broken-methods:missing_loss): loss "
        "'lle_broken_methods.losses:Gone' (an AuxiliaryLoss subclass) cannot be used: "
        "AttributeError: module 'lle_broken_methods.losses' has no attribute 'Gone'")


LEARNER_SCRIPT = """
import gymnasium as gym, numpy as np
from ray.rllib.core import DEFAULT_MODULE_ID
from ray.rllib.policy.sample_batch import MultiAgentBatch, SampleBatch
from lle_service.builder import build_algorithm_config
from lle_service.config import Experiment
from rllib_models.aux_losses import AuxiliaryLossError

for method in ("vector_loss", "own_fusion", "sac_spr"):
    exp = Experiment.model_validate({"env": "Pendulum-v1", "method": method,
                                     "sac": %(tiny)r, "stop": {"env_steps": 6000}})
    spaces = {DEFAULT_MODULE_ID: (gym.spaces.Box(-np.inf, np.inf, (3,), np.float32),
                                  gym.spaces.Box(-1.0, 1.0, (1,), np.float32))}
    learner = build_algorithm_config(exp).build_learner(spaces=spaces)
    columns = {"obs": np.ones((64, 3), np.float32), "actions": np.zeros((64, 1), np.float32),
               "rewards": np.zeros(64, np.float32), "new_obs": np.ones((64, 3), np.float32),
               "terminateds": np.zeros(64, np.float32)}
    try:
        learner.update(batch=MultiAgentBatch({DEFAULT_MODULE_ID: SampleBatch(columns)}, 64),
                       minibatch_size=32, timesteps={"num_env_steps_sampled_lifetime": 777})
        module = learner.module[DEFAULT_MODULE_ID]
        print("UPDATED", method, type(getattr(module, "fusion", None)).__name__)
    except AuxiliaryLossError as err:
        print("ERROR", err)
"""


def test_the_real_learner_fails_a_non_scalar_loss_and_builds_a_plugin_fusion(broken, tmp_path):
    script = tmp_path / "learner.py"
    script.write_text(LEARNER_SCRIPT % {"tiny": TINY})
    env = {**os.environ, "PYTHONPATH": os.pathsep.join([str(broken), str(REPO)])}
    res = subprocess.run([sys.executable, str(script)], cwd=tmp_path, env=env,
                         capture_output=True, text=True, timeout=300)
    assert res.stdout.splitlines() == [
        "ERROR method vector_loss (plugin lle-broken-methods:vector_loss): its loss has "
        "shape [32], expected a scalar (shape []) (at env step 777, critic update 1)",
        "UPDATED own_fusion Swap",  # a plugin's own fusion of its second encoder
        "UPDATED sac_spr NoneType"], res.stderr  # a built-in beside a broken plugin trains


@pytest.mark.integration
def test_a_non_finite_plugin_loss_fails_the_run_with_one_line(broken, tmp_path):
    uri = f"sqlite:///{tmp_path}/mlflow.db"
    res = run_cli("train", str(write_experiment(tmp_path, "nan_loss")), "--tracking-uri", uri,
                  "--quiet", cwd=tmp_path, pythonpath=broken, timeout=600)
    # The first update follows the 64 warm-up steps and one step of the policy.
    expected = ("method nan_loss (plugin lle-broken-methods:nan_loss): its loss is nan, "
                "expected a finite scalar (at env step 65, critic update 1)")
    assert res.returncode == 1 and "Traceback" not in res.stderr, res.stderr
    assert res.stderr.strip().splitlines()[-1] == f"error: {expected}"
    client = MlflowClient(tracking_uri=uri)
    (run,) = client.search_runs([client.get_experiment_by_name("broken-plugins").experiment_id])
    assert run.info.status == "FAILED"
    assert run.data.tags["error"] == f"AuxiliaryLossError: {expected}"


# ---- the example plugin in a sweep and its report ------------------------------------------


@pytest.mark.integration
def test_a_sweep_with_the_example_method_and_its_report(ray_local, mlflow_server, in_tmp_cwd):
    from lle_service.cli import main
    from lle_service.orchestration.sweep.driver import run_sweep

    sweep = Sweep.model_validate({
        "name": "test-plugin-sweep",
        "base": {"env": "Pendulum-v1", "sac": {**TINY, "buffer_size": 5000},
                 "protocol": {"preset": "default", "learning_starts": 100, "batch_size": 32,
                              "lle_batch_size": 64},
                 "lle": {"token_size": 8, "n_max_w": 5, "n_max_z": 5},
                 "stop": {"env_steps": 200}, "eval": {"episodes": 1},
                 "tracking": {"log_every_env_steps": 100, "log_checkpoint": False}},
        "grid": {"method": ["sac_lle", "sac_inverse"]},
        "method_options": {"sac_inverse": {"lr": 0.002}},
        "checkpoint": {"every_iterations": 3},
    })
    result = run_sweep(sweep, tracking_uri=mlflow_server, storage=str(in_tmp_cwd / "tune"),
                       say=lambda _line: None)
    assert result.ok, result.trials
    client = MlflowClient(tracking_uri=mlflow_server)
    runs = client.search_runs([client.get_experiment_by_name(
        "test-plugin-sweep").experiment_id])
    (plugin_run,) = [r for r in runs if r.data.tags["method"] == "sac_inverse"]
    assert plugin_run.data.params["method_options.lr"] == "0.002"
    # The logged MSE against the logged mean absolute error of the same updates: mean(e^2)
    # >= mean(|e|)^2 (Jensen; also for any averaging of both over updates), and finite.
    mse = plugin_run.data.metrics["aux/sac_inverse"]
    mae = plugin_run.data.metrics["aux/inverse_abs_error"]
    assert np.isfinite(mse) and 0 < mae and mse >= mae ** 2 * (1 - 1e-6), (mse, mae)

    out = in_tmp_cwd / "report"
    assert main(["report", "--sweep-id", result.sweep_id, "--tracking-uri", mlflow_server,
                 "--out", str(out), "--bootstrap-reps", "50", "--no-checkpoints",
                 "--no-log"]) == 0
    with (out / "tables" / "probability_of_improvement.csv").open() as f:
        pairs = [(row["x"], row["y"]) for row in csv.DictReader(f)]
    assert pairs == [("sac_lle", "sac_inverse")]
    with (out / "tables" / "final_scores.csv").open() as f:
        assert {row["variant"] for row in csv.DictReader(f)} == {"sac_lle", "sac_inverse"}
