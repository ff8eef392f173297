"""The package layout is the architecture (docs/design.md "Layers"): imports run one way, and
the command line stays light. Read from the source with ``ast`` (every import, also those
inside functions), and checked in a fresh interpreter for what ``--help`` and ``validate``
actually import."""

from __future__ import annotations

import ast
import re
import subprocess
import sys
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[1]
HEAVY = ("torch", "ray", "mlflow", "matplotlib")


def module_name(path: Path) -> str:
    parts = list(path.relative_to(REPO).with_suffix("").parts)
    if parts[-1] == "__init__":
        parts.pop()
    return ".".join(parts)


def imports_of(path: Path) -> set[str]:
    """Every module ``path`` imports (absolute names; relative imports resolved)."""
    tree = ast.parse(path.read_text())
    package = module_name(path).split(".")
    if path.name != "__init__.py":
        package = package[:-1]
    found: set[str] = set()
    for node in ast.walk(tree):
        if isinstance(node, ast.Import):
            found.update(alias.name for alias in node.names)
        elif isinstance(node, ast.ImportFrom):
            if node.level:
                base = package[: len(package) - node.level + 1]
                found.add(".".join(base + ([node.module] if node.module else [])))
            elif node.module:
                found.add(node.module)
    return found


def sources(package: str) -> list[Path]:
    return sorted((REPO / package.replace(".", "/")).rglob("*.py"))


def offenders(package: str, forbidden: tuple[str, ...]) -> dict[str, list[str]]:
    out = {}
    for path in sources(package):
        bad = sorted(m for m in imports_of(path)
                     if any(m == f or m.startswith(f + ".") for f in forbidden))
        if bad:
            out[module_name(path)] = bad
    return out


@pytest.mark.parametrize("package, forbidden", [
    # RLlib glue and maths never know about the service.
    ("rllib_models", ("lle_service",)),
    # The layers below orchestration never import it, the report or the CLI.
    ("lle_service.config", ("lle_service.builder", "lle_service.orchestration",
                            "lle_service.report", "lle_service.cli", "lle_service.tracking",
                            "rllib_models", "torch", "ray", "mlflow", "matplotlib")),
    ("lle_service.envs", ("lle_service.config", "lle_service.builder",
                          "lle_service.orchestration", "lle_service.report", "lle_service.cli",
                          "rllib_models", "ray", "mlflow")),
    ("lle_service.tracking", ("lle_service.builder", "lle_service.orchestration",
                              "lle_service.report", "lle_service.cli", "rllib_models")),
    ("lle_service.builder", ("lle_service.orchestration", "lle_service.report",
                             "lle_service.cli", "lle_service.tracking")),
    ("lle_service.rollout", ("lle_service.orchestration", "lle_service.report",
                             "lle_service.cli", "lle_service.tracking", "rllib_models")),
    ("lle_service.checkpoints", ("lle_service.orchestration", "lle_service.report",
                                 "lle_service.cli")),
    # Provenance runs in every tracked process (and in a bare image build): stdlib only.
    ("lle_service.provenance", ("lle_service.config", "lle_service.builder",
                                "lle_service.orchestration", "lle_service.report",
                                "lle_service.cli", "lle_service.tracking", "rllib_models",
                                "torch", "ray", "mlflow", "matplotlib", "robosuite", "mujoco")),
    # Plugin discovery is read by the config layer and every --help: stdlib only.
    ("lle_service.plugins", ("lle_service.config", "lle_service.envs", "lle_service.builder",
                             "lle_service.orchestration", "lle_service.report",
                             "lle_service.cli", "rllib_models", "torch", "ray", "mlflow",
                             "pydantic", "matplotlib")),
    # The report sits beside orchestration: neither imports the other, nor the command line
    # above them (a helper their command modules need lives below: lle_service.console).
    ("lle_service.orchestration", ("lle_service.report", "lle_service.cli")),
    ("lle_service.report", ("lle_service.orchestration", "lle_service.builder",
                            "lle_service.cli")),
])
def test_imports_run_one_way(package, forbidden):
    if not (REPO / package.replace(".", "/")).is_dir():
        path = REPO / (package.replace(".", "/") + ".py")
        found = {m for m in imports_of(path) if any(m == f or m.startswith(f + ".")
                                                    for f in forbidden)}
        assert not found, f"{package} imports {sorted(found)}"
        return
    assert offenders(package, forbidden) == {}


def test_the_lle_maths_imports_only_torch_and_the_standard_library():
    allowed_third_party = {"torch"}
    for name in ("lle.py", "sac_losses.py"):
        found = {m.split(".")[0] for m in imports_of(REPO / "rllib_models" / name)}
        third_party = found - set(sys.stdlib_module_names) - {"__future__"}
        assert third_party <= allowed_third_party, (name, third_party)


def test_the_console_helpers_import_only_the_standard_library():
    # Command modules import lle_service.console at module level: anything more would load
    # on every `--help`, and a layer it imported could not import it back.
    found = {m.split(".")[0] for m in imports_of(REPO / "lle_service" / "console.py")}
    assert found - set(sys.stdlib_module_names) - {"__future__"} == set(), found


def test_every_module_says_what_it_owns():
    missing = [module_name(p) for pkg in ("lle_service", "rllib_models") for p in sources(pkg)
               if ast.get_docstring(ast.parse(p.read_text())) is None]
    assert missing == []


def heavy_modules_after(argv: list[str]) -> tuple[int, list[str], str]:
    """Exit code, heavy top-level packages imported, and output of ``lle-service argv``
    run in a fresh interpreter."""
    code = (
        "import sys\n"
        "from lle_service.cli import main\n"
        "try:\n"
        f"    rc = main({argv!r})\n"
        "except SystemExit as e:\n"
        "    rc = e.code\n"
        f"heavy = sorted({{m.split('.')[0] for m in sys.modules}} & {set(HEAVY)!r})\n"
        "print('HEAVY', ','.join(heavy))\n"
        "sys.exit(rc or 0)\n"
    )
    res = subprocess.run([sys.executable, "-c", code], cwd=REPO, capture_output=True,
                         text=True, timeout=120)
    line = [ln for ln in res.stdout.splitlines() if ln.startswith("HEAVY")][-1]
    heavy = [m for m in line.removeprefix("HEAVY").strip().split(",") if m]
    return res.returncode, heavy, res.stdout + res.stderr


@pytest.mark.parametrize("argv", [
    ["--help"],
    *[[name, "--help"] for name in ("train", "validate", "envs", "methods", "sweep", "submit",
                                    "status", "logs", "report", "attention", "references")],
    ["validate", "tune_configs/quickstart.yaml", "tune_configs/paper_dexgym.yaml"],
    # An installed method's plugin (the Makefile's test install) loads its spec only.
    ["methods"],
    ["validate", "examples/inverse_dynamics/pendulum_sweep.yaml"],
])
def test_help_and_validate_import_no_heavy_library(argv):
    rc, heavy, output = heavy_modules_after(argv)
    assert rc == 0, output
    assert heavy == [], f"lle-service {' '.join(argv)} imported {heavy}"


def test_top_level_help_lists_every_command_with_one_line():
    from lle_service.cli import COMMANDS

    rc, _, output = heavy_modules_after(["--help"])
    assert rc == 0
    lines = output.splitlines()
    for name, (help_line, _) in COMMANDS.items():
        # The name and its whole help on one line of an 80-column terminal.
        row = [ln for ln in lines if re.fullmatch(rf"\s+{name}\s{{2,}}\S.*", ln)]
        assert len(row) == 1 and row[0].split(None, 1)[1] == help_line, (name, output)
        assert len(row[0]) <= 80, row[0]
