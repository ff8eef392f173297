"""The config schema: round trips, presets and overrides, and a corpus of bad configs whose
errors must name the field (and file and line) before anything expensive starts."""

from __future__ import annotations

import math
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest
import yaml

from lle_service.config import (
    PROTOCOL_PRESETS,
    ConfigError,
    Experiment,
    Sweep,
    apply_overrides,
    load_config,
    parse_config,
    sweep_axes,
)

REPO = Path(__file__).resolve().parents[1]

MINIMAL = {"env": {"name": "Pendulum-v1"}, "method": "sac", "stop": {"env_steps": 6000}}


def write(tmp_path: Path, text: str, name: str = "config.yaml") -> Path:
    path = tmp_path / name
    path.write_text(textwrap.dedent(text))
    return path


def errors_of(tmp_path: Path, text: str) -> list[str]:
    with pytest.raises(ConfigError) as info:
        load_config(write(tmp_path, text))
    return info.value.errors


def test_minimal_experiment_fills_defaults_from_default_preset():
    exp = Experiment.model_validate(MINIMAL)
    assert exp.protocol.preset == "default"
    for key, value in PROTOCOL_PRESETS["default"].items():
        assert getattr(exp.protocol, key) == value
    assert exp.sac.gamma == 0.99 and exp.sac.tau == 0.005
    assert exp.lle.window == 5 and exp.lle.w_solver == "closed_form"


def test_round_trip_through_resolved_yaml_is_identical():
    exp = Experiment.model_validate(
        {**MINIMAL, "protocol": {"preset": "robosuite", "batch_size": 64}, "seed": 3,
         "env": {"name": "Lift", "options": {"control_freq": 10}},
         "stop": {"env_steps": 5000}}
    )
    again = Experiment.model_validate(yaml.safe_load(exp.resolved_yaml()))
    assert again == exp
    assert again.protocol.batch_size == 64  # override kept
    assert again.protocol.gradient_steps == 1000  # rest from the robosuite preset
    assert again.env.options["control_freq"] == 10
    assert again.env.options["robot"] == "Panda"  # env option defaults are filled in


def test_protocol_preset_as_plain_string(tmp_path):
    exp = load_config(write(tmp_path, """
        env: Pendulum-v1
        method: sac
        protocol: robosuite
        stop: {env_steps: 10000}
    """))
    assert exp.protocol.train_every == 2500 and exp.protocol.target_network_frequency == 5


def test_every_shipped_config_validates():
    files = sorted((REPO / "tune_configs").glob("*.yaml"))
    assert {"quickstart.yaml", "quickstart_sweep.yaml"} <= {p.name for p in files}
    for path in files:
        config = load_config(path)
        if isinstance(config, Sweep):
            # Every grid point is a valid experiment, one per combination of the axes.
            axes = sweep_axes(config)
            assert len(config.expand()) == math.prod(len(values) for _, values in axes), path
        else:
            assert isinstance(config, Experiment), path


@pytest.mark.parametrize(
    ("body", "field", "hint"),
    [
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\nbogus: 1\n", "bogus",
         "Extra inputs are not permitted"),
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\nsac: {gama: 0.9}\n",
         "sac.gama", "Extra inputs"),
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\nsac: {gamma: fast}\n",
         "sac.gamma", "valid number"),
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: many}\n", "stop.env_steps",
         "valid integer"),
        ("env: NotAnEnv-v0\nmethod: sac\nstop: {env_steps: 6000}\n", "env.name",
         "known environments: "),
        # Built-in and installed names (the test install adds the example's sac_inverse*
        # and the tests' plugin's host_sync_loss).
        ("env: Pendulum-v1\nmethod: sac_magic\nstop: {env_steps: 6000}\n", "method",
         "unknown method 'sac_magic'; allowed: concat, host_sync_loss, mlp_fusion, "
         "no_regularizer, sac, sac_dbc, "),
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: -5}\n", "stop.env_steps",
         "greater than 0"),
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\n"
         "protocol: {preset: robosuite, batch_size: 0}\n", "protocol.batch_size",
         "greater than 0"),
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\n"
         "protocol: {preset: robosuite, gradient_stepz: 5}\n", "protocol.gradient_stepz",
         "Extra inputs"),
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\nprotocol: fastest\n",
         "protocol", "allowed: robosuite, default"),
        ("env: {name: Lift, options: {robto: UR5e}}\nmethod: sac\nstop: {env_steps: 6000}\n",
         "env.options.robto", "Extra inputs"),
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\nlle: {w_solver: svd}\n",
         "lle.w_solver", "'gradient_descent' or 'closed_form'"),
        ("env: Pendulum-v1\nmethod: sac\n", "stop", "Field required"),
        ("env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 100}\n", "<top level>",
         "protocol.learning_starts"),
    ],
)
def test_bad_config_error_names_the_field(tmp_path, body, field, hint):
    errors = errors_of(tmp_path, body)
    joined = "\n".join(errors)
    assert f": {field}: " in joined, joined
    assert hint in joined, joined
    assert str(tmp_path / "config.yaml") in joined


def test_error_reports_the_line_of_the_bad_field(tmp_path):
    errors = errors_of(tmp_path, """\
        env: Pendulum-v1
        method: sac
        stop:
          env_steps: 6000
        sac:
          tau: 2.0
    """)
    assert len(errors) == 1
    assert errors[0].startswith(f"{tmp_path / 'config.yaml'}:6: sac.tau:"), errors


def test_all_errors_are_reported_at_once(tmp_path):
    errors = errors_of(tmp_path, """\
        env: Pendulum-v1
        method: nope
        stop: {env_steps: 0}
        seed: -1
    """)
    fields = {e.split(": ")[1] for e in errors}
    assert {"method", "stop.env_steps", "seed"} <= fields, errors


def test_invalid_yaml_names_file_and_line(tmp_path):
    errors = errors_of(tmp_path, "env: Pendulum-v1\nmethod: [sac\n")
    assert len(errors) == 1 and "invalid YAML" in errors[0]
    assert errors[0].startswith(str(tmp_path / "config.yaml") + ":")


def test_overrides_are_validated():
    exp = Experiment.model_validate(MINIMAL)
    assert apply_overrides(exp, ["stop.env_steps=9000"]).stop.env_steps == 9000
    with pytest.raises(ConfigError, match="sac.tau"):
        apply_overrides(exp, ["sac.tau=-1"])


# ---- sweeps ------------------------------------------------------------------------


SWEEP = """\
    name: tiny
    base:
      env: Pendulum-v1
      method: sac
      stop: {env_steps: 6000}
    grid:
      env: [Pendulum-v1, {name: InvertedPendulum-v5}]
      seed: [0, 1, 2]
      params:
        sac.tau: [0.005, 0.01]
"""


def test_sweep_expands_to_the_full_grid(tmp_path):
    sweep = load_config(write(tmp_path, SWEEP))
    assert isinstance(sweep, Sweep)
    exps = sweep.expand()
    assert len(exps) == 2 * 3 * 2
    combos = {(e.env.name, e.seed, e.sac.tau) for e in exps}
    assert len(combos) == 12
    assert {e.env.name for e in exps} == {"Pendulum-v1", "InvertedPendulum-v5"}


def test_sweep_grid_value_errors_name_the_path_before_anything_runs(tmp_path):
    bad = SWEEP.replace("sac.tau: [0.005, 0.01]", "sac.tau: [0.005, 7]")
    errors = errors_of(tmp_path, bad)
    assert errors and all("base.sac.tau" in e for e in errors), errors
    assert "sac.tau=7" in errors[0]


def test_sweep_unknown_hyperparameter_path(tmp_path):
    bad = SWEEP.replace("sac.tau: [0.005, 0.01]", "sac.tua: [0.1]")
    errors = errors_of(tmp_path, bad)
    assert any("base.sac.tua" in e and "Extra inputs" in e for e in errors), errors


def test_sweep_bad_base_reports_base_fields(tmp_path):
    bad = SWEEP.replace("method: sac", "method: sac_x")
    errors = errors_of(tmp_path, bad)
    assert any(": base.method:" in e for e in errors), errors


def test_parse_config_rejects_non_mapping():
    with pytest.raises(ConfigError, match="mapping"):
        parse_config(["env"], source="x.yaml")


# ---- CLI -----------------------------------------------------------------------------


def run_cli(*args: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lle_service.cli", *args],
                          capture_output=True, text=True, timeout=120)


def test_cli_validate_ok_and_bad(tmp_path):
    ok = run_cli("validate", str(REPO / "tune_configs" / "quickstart.yaml"))
    assert ok.returncode == 0, ok.stderr
    assert ok.stdout.strip() == (f"OK {REPO / 'tune_configs' / 'quickstart.yaml'}: experiment "
                                 "Pendulum-v1-sac-s0 (10,000 env steps, protocol default)")
    bad = write(tmp_path, "env: Pendulum-v1\nmethod: sac\nstop: {env_steps: -1}\n")
    res = run_cli("validate", str(bad))
    assert res.returncode == 1
    assert "stop.env_steps" in res.stderr and str(bad) in res.stderr


def test_cli_train_rejects_bad_config_before_starting_ray(tmp_path):
    bad = write(tmp_path, "env: Pendulum-v1\nmethod: sac\nstop: {env_steps: 6000}\nsac: {x: 1}\n")
    res = run_cli("train", str(bad))
    assert res.returncode == 2
    assert "sac.x" in res.stderr
    assert "ray" not in res.stderr.lower()  # nothing started


def test_cli_help_documents_every_flag():
    res = run_cli("train", "--help")
    assert res.returncode == 0
    for flag in ("--tracking-uri", "--address", "--set", "--no-tracking", "--quiet"):
        assert flag in res.stdout
