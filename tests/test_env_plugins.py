"""Env plugins: installed packages that add environments through the ``lle_service.envs`` entry
point group (lle_service/envs/registry.py, docs/extending.md "Add an environment").

Real installations only: the tests' own plugin ``lle-test-envs`` (tests/plugins/lle_test_envs,
installed editable into the test venv by ``make test``), and ``lle-broken-envs``
(tests/plugins/lle_broken_envs), whose entry points fail in every way a plugin can, installed
here with pip into a temporary ``--target`` folder put on the PYTHONPATH of the command-line
processes that use it. Each broken entry point must be one line naming the plugin and the
problem, before anything starts, and leave every other env usable.
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import sys
import textwrap
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
BROKEN_SOURCE = REPO / "tests" / "plugins" / "lle_broken_envs"
BROKEN = "lle-broken-envs"
#: In the order they are reported: the plugins sorted by package and entry point, then the
#: names several plugins register.
EXPECTED_PROBLEMS = [
    f"plugin {BROKEN}:builtin_name registers 'Pendulum-v1', which is built in (lle-service); "
    "rename it (the plugin is not used)",
    f"plugin {BROKEN}:fails_on_import (lle_service.envs = "
    "'lle_broken_envs.needs_missing:ENV_SPECS') failed to load: ModuleNotFoundError: No module "
    "named 'lle_no_such_dependency'",
    f"plugin {BROKEN}:wrong_kind (lle_service.envs = 'lle_broken_envs.wrong_kind:env_specs') "
    "gave a dict, not an lle_service.envs.EnvSpec, an iterable of them, or a callable returning "
    "those",
    f"environment 'FlakyPendulum-v1' is registered by several plugins ({BROKEN}:taken_name, "
    "lle-test-envs:lle_test_envs); none of them is used, uninstall all but one",
]


@pytest.fixture(scope="module")
def broken_plugin(tmp_path_factory) -> dict[str, str]:
    """``lle-broken-envs`` installed by pip into a --target folder (from a copy of its
    source: a build writes into the source tree); the environment of a process that has it."""
    root = tmp_path_factory.mktemp("broken-plugin")
    source = shutil.copytree(BROKEN_SOURCE, root / "source")
    target = root / "site"
    subprocess.run([sys.executable, "-m", "pip", "install", "--quiet", "--no-deps",
                    "--no-build-isolation", "--no-index", "--target", str(target), str(source)],
                   check=True, capture_output=True, text=True, timeout=300)
    return {**os.environ, "PYTHONPATH": os.pathsep.join([str(target), str(REPO)]),
            "LLE_BROKEN_ENVS_MARKER": str(root / "imported.txt")}


def cli(env: dict[str, str], *args: str, cwd: Path) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "lle_service.cli", *args], cwd=cwd, env=env,
                          capture_output=True, text=True, timeout=300)


def experiment(tmp_path: Path, env_name: str) -> Path:
    path = tmp_path / f"{env_name}.yaml"
    path.write_text(f"env: {env_name}\nmethod: sac\nstop: {{env_steps: 6000}}\n")
    return path


def test_an_installed_plugin_env_is_found_by_entry_point_only_when_asked_for():
    """lle-test-envs's envs come from its entry point, registered like the built-ins with their
    package; its module is not even imported while only built-in names are used."""
    code = textwrap.dedent("""
        import json, sys
        from lle_service.envs import get_env_spec, make_env
        get_env_spec("Pendulum-v1"), get_env_spec("gymnasium:Reacher-v5")
        before = "lle_test_envs" in sys.modules
        spec = get_env_spec("FlakyPendulum-v1")
        env = make_env("FlakyPendulum-v1", horizon=3, seed=0)
        env.reset()
        steps = [env.step(env.action_space.sample())[3] for _ in range(3)]
        print(json.dumps([before, "lle_test_envs" in sys.modules, spec.package, steps]))
    """)
    res = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True,
                         cwd=REPO, timeout=120)
    assert res.returncode == 0, res.stderr
    assert json.loads(res.stdout) == [False, True, "lle-test-envs", [False, False, True]]


def test_a_broken_plugin_costs_nothing_while_built_in_envs_are_used(broken_plugin, tmp_path):
    marker = Path(broken_plugin["LLE_BROKEN_ENVS_MARKER"])
    for args in (["--help"], ["validate", str(experiment(tmp_path, "Pendulum-v1"))],
                 ["validate", str(experiment(tmp_path, "gymnasium:Pendulum-v1"))]):
        res = cli(broken_plugin, *args, cwd=tmp_path)
        assert res.returncode == 0 and res.stderr == "", (args, res.stderr)
    assert not marker.exists()  # no entry point of the group was loaded


def test_envs_lists_every_usable_env_and_one_line_per_broken_plugin(broken_plugin, tmp_path):
    res = cli(broken_plugin, "envs", cwd=tmp_path)
    assert res.returncode == 1
    assert res.stderr.splitlines() == [f"error: {line}" for line in EXPECTED_PROBLEMS]
    rows = {line.split()[0]: line.split()[2] for line in res.stdout.splitlines()[2:-1]}
    assert rows["Pendulum-v1"] == "lle-service" and rows["Lift"] == "lle-service"
    assert rows["FinePendulum-v1"] == BROKEN and rows["ProbePendulum-v1"] == "lle-test-envs"
    for unused in ("FlakyPendulum-v1", "AlsoFromBuiltinName-v0", "WrongKind-v0"):
        assert unused not in rows
    assert res.stdout.splitlines()[-1].startswith("Any Gymnasium id works too: env: gymnasium:")
    as_json = cli(broken_plugin, "envs", "--json", cwd=tmp_path)
    assert as_json.returncode == 1 and as_json.stderr == res.stderr
    listed = {r["name"]: r for r in json.loads(as_json.stdout)}
    assert listed.keys() == rows.keys()
    assert (listed["FinePendulum-v1"]["package"], listed["FinePendulum-v1"]["obs_dim"]) == (
        BROKEN, 3)


@pytest.mark.parametrize("env_name, expected", [
    # The name the refused entry point would have added: the problems come first in its line.
    ("AlsoFromBuiltinName-v0", "env.name: unknown environment 'AlsoFromBuiltinName-v0'; "
                               + "; ".join(EXPECTED_PROBLEMS[:3])),
    ("WrongKind-v0", f"plugin {BROKEN}:wrong_kind (lle_service.envs = "),
    ("FlakyPendulum-v1", f"env.name: {EXPECTED_PROBLEMS[3]}"),
])
def test_a_broken_plugin_is_one_line_naming_it_before_anything_starts(broken_plugin, tmp_path,
                                                                      env_name, expected):
    path = experiment(tmp_path, env_name)
    res = cli(broken_plugin, "validate", str(path), cwd=tmp_path)
    assert res.returncode == 1 and res.stdout == ""
    header, line = res.stderr.splitlines()
    assert header == f"INVALID {path}: 1 error(s)" and expected in line, line
    assert line.startswith(f"  {path}:1: env.name: ") and "Traceback" not in res.stderr
    train = cli(broken_plugin, "train", str(path), "--no-tracking", cwd=tmp_path)
    assert train.returncode == 2 and train.stdout == ""
    assert train.stderr.splitlines() == [line.strip()]
    assert not (tmp_path / "mlflow.db").exists() and not (tmp_path / "checkpoints").exists()


def test_the_good_entry_point_of_a_broken_package_stays_usable(broken_plugin, tmp_path):
    path = experiment(tmp_path, "FinePendulum-v1")
    res = cli(broken_plugin, "validate", str(path), cwd=tmp_path)
    assert res.returncode == 0 and res.stderr == "", res.stderr
    assert res.stdout.startswith(f"OK {path}: experiment FinePendulum-v1-sac-s0")
