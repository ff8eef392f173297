"""Provenance tags: the commit and dirty flag of a checkout (asked of git by the
test itself), of a staged copy without .git (the record `lle-service submit` writes), of a
copy with neither ("unknown", never an error); the installed versions against the packages'
own ``__version__``; the tags on a real MLflow run and on a restored run whose code changed."""

from __future__ import annotations

import json
import shutil
import subprocess
import sys
from pathlib import Path

import pytest
from mlflow.tracking import MlflowClient

from lle_service import provenance
from lle_service.orchestration.jobs import stage_working_dir

REPO = Path(__file__).resolve().parents[1]
#: Prints the provenance tags of the lle_service found first on sys.path (the copy under test)
#: and whether computing them imported any heavy package.
PRINT_TAGS = (
    "import json, sys\n"
    "from lle_service.provenance import provenance_tags, PROJECT_ROOT\n"
    "tags = provenance_tags()\n"
    "heavy = sorted({'torch', 'ray', 'mlflow', 'robosuite', 'mujoco'} & set(sys.modules))\n"
    "print(json.dumps({'tags': tags, 'root': str(PROJECT_ROOT), 'heavy': heavy}))\n"
)


def git(cwd: Path, *args: str) -> str:
    return subprocess.run(["git", *args], cwd=cwd, capture_output=True, text=True, check=True,
                          timeout=60).stdout.strip()


def tags_of_copy(root: Path) -> dict:
    """provenance_tags() as computed by the copy of the package at ``root``, in a fresh
    interpreter started outside any checkout."""
    done = subprocess.run([sys.executable, "-c", PRINT_TAGS], cwd=root.parent,
                          env={"PATH": "/usr/bin:/bin", "PYTHONPATH": str(root),
                               "HOME": str(root.parent)},
                          capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stderr
    out = json.loads(done.stdout.splitlines()[-1])
    assert Path(out["root"]) == root.resolve()  # the copy's module ran, not the checkout's
    return out


def mini_project(root: Path) -> Path:
    """A git checkout holding the provenance module the way the project does."""
    (root / "lle_service").mkdir(parents=True)
    shutil.copy2(REPO / "lle_service" / "__init__.py", root / "lle_service" / "__init__.py")
    shutil.copy2(REPO / "lle_service" / "provenance.py", root / "lle_service" / "provenance.py")
    shutil.copy2(REPO / ".gitignore", root / ".gitignore")  # __pycache__ is not a change
    (root / "docs").mkdir()
    (root / "docs" / "notes.md").write_text("notes\n")
    git(root, "init", "-q")
    git(root, "add", "-A")
    git(root, "-c", "user.name=t", "-c", "user.email=t@t", "commit", "-qm", "init")
    return root


def test_a_checkout_records_its_head_and_whether_its_code_changed(tmp_path):
    root = mini_project(tmp_path / "proj")
    head = git(root, "rev-parse", "HEAD")
    out = tags_of_copy(root)
    assert out["heavy"] == []  # importlib.metadata only: nothing imported
    tags = out["tags"]
    assert tags["provenance.git_commit"] == head == tags["mlflow.source.git.commit"]
    assert tags["provenance.git_dirty"] == "false" and tags["provenance.commit_source"] == "git"

    (root / "docs" / "notes.md").write_text("edited docs do not change what runs\n")
    (root / "docs" / "new.md").write_text("untracked\n")
    assert tags_of_copy(root)["tags"]["provenance.git_dirty"] == "false"
    (root / "rllib_models").mkdir()
    (root / "rllib_models" / "new.py").write_text("x = 1\n")  # untracked code is a change
    assert tags_of_copy(root)["tags"]["provenance.git_dirty"] == "true"
    (root / "rllib_models" / "new.py").unlink()
    with (root / "lle_service" / "__init__.py").open("a") as handle:
        handle.write("# local edit\n")
    tags = tags_of_copy(root)["tags"]
    assert tags["provenance.git_dirty"] == "true" and tags["provenance.git_commit"] == head


def test_a_staged_working_dir_carries_the_submitting_checkouts_commit(tmp_path):
    dest = tmp_path / "stage"
    dest.mkdir()
    stage_working_dir(REPO / "tune_configs" / "quickstart_sweep.yaml", dest)
    assert not (dest / ".git").exists()
    tags = tags_of_copy(dest)["tags"]
    assert tags["provenance.git_commit"] == git(REPO, "rev-parse", "HEAD")
    changed = git(REPO, "status", "--porcelain", "--untracked-files=all", "--",
                  *provenance.CODE_PATHS)
    assert tags["provenance.git_dirty"] == ("true" if changed else "false")
    assert tags["provenance.commit_source"].startswith("record (lle-service submit at ")


def test_a_copy_without_git_or_record_is_unknown_even_inside_another_repository(tmp_path):
    outer = mini_project(tmp_path / "outer")  # some unrelated repository around the copy
    copy = outer / "vendored" / "lle-service"
    (copy / "lle_service").mkdir(parents=True)
    for name in ("__init__.py", "provenance.py"):
        shutil.copy2(REPO / "lle_service" / name, copy / "lle_service" / name)
    tags = tags_of_copy(copy)["tags"]
    assert tags["provenance.git_commit"] == "unknown" != git(outer, "rev-parse", "HEAD")
    assert tags["provenance.git_dirty"] == "unknown"
    assert tags["provenance.commit_source"] == "none"
    assert "mlflow.source.git.commit" not in tags

    record = copy / "lle_service" / "_provenance.json"
    for bad in ("not json", json.dumps({"git_commit": "HEAD; rm -rf /"}), json.dumps([1])):
        record.write_text(bad)
        assert tags_of_copy(copy)["tags"]["provenance.git_commit"] == "unknown"
    sha = "0123456789abcdef0123456789abcdef01234567"
    record.write_text(json.dumps({"git_commit": sha, "git_dirty": "maybe",
                                  "recorded_by": "docker build"}))
    tags = tags_of_copy(copy)["tags"]
    assert tags["provenance.git_commit"] == sha and tags["provenance.git_dirty"] == "unknown"
    assert tags["provenance.commit_source"] == "record (docker build)"


def test_versions_are_the_installed_packages_own():
    import gymnasium
    import mlflow
    import mujoco
    import numpy
    import ray
    import torch

    versions = provenance.version_tags()
    assert versions == {
        "version.torch": torch.__version__, "version.ray": ray.__version__,
        "version.mlflow": mlflow.__version__, "version.mujoco": mujoco.__version__,
        "version.gymnasium": gymnasium.__version__, "version.numpy": numpy.__version__,
        # robosuite is not imported for its version (seconds and warnings): its pin.
        "version.robosuite": next(line.split("==")[1] for line in
                                  (REPO / "requirements.lock").read_text().splitlines()
                                  if line.startswith("robosuite==")),
    }


@pytest.mark.integration
def test_runs_are_tagged_and_a_restore_with_other_code_is_flagged(mlflow_server, monkeypatch,
                                                                  in_tmp_cwd):
    from lle_service import tracking

    tracker = tracking.RunTracker(uri=mlflow_server, experiment="provenance", run_name="r",
                                  params={}, tags={"env": "E"}, resolved_yaml="x: 1\n")
    client = MlflowClient(tracking_uri=mlflow_server)
    tags = client.get_run(tracker.run_id).data.tags
    assert tags["provenance.git_commit"] == git(REPO, "rev-parse", "HEAD")
    assert tags["provenance.git_dirty"] in ("true", "false")
    assert tags["hardware.cpu"] and tags["version.torch"].startswith("2.13.0")
    tracker.set_status("FAILED")

    tracking.RunTracker.attach(uri=mlflow_server, run_id=tracker.run_id)  # same code
    assert "provenance.restored_with" not in client.get_run(tracker.run_id).data.tags
    newer = {**provenance.provenance_tags(), "version.ray": "9.9.9"}
    monkeypatch.setattr(tracking, "provenance_tags", lambda: newer)
    tracking.RunTracker.attach(uri=mlflow_server, run_id=tracker.run_id)
    flagged = client.get_run(tracker.run_id).data.tags
    assert flagged["provenance.restored_with"] == f"version.ray: {tags['version.ray']} -> 9.9.9"
    assert flagged["version.ray"] == tags["version.ray"]  # the first attempt's stay
