"""`report --out` and `attention --out` never delete what they did not write:
the staging/manifest rules of ``lle_service.report.output``, and the commands."""

from __future__ import annotations

import json
import os
import socket
from pathlib import Path

import pytest

from lle_service.cli import main
from lle_service.report.output import (
    MANIFEST,
    OutputError,
    check_out_dir,
    staged_output,
)


def write(root: Path, files: dict[str, str]) -> None:
    for rel, text in files.items():
        (root / rel).parent.mkdir(parents=True, exist_ok=True)
        (root / rel).write_text(text)


def tree(root: Path) -> dict[str, str]:
    """{relative path: content} of the files under ``root`` (binary files as latin-1)."""
    return {p.relative_to(root).as_posix(): p.read_bytes().decode("latin-1")
            for p in sorted(root.rglob("*")) if p.is_file() and p.name != MANIFEST}


def run(out: Path, files: dict[str, str]) -> None:
    with staged_output(out, "report") as staging:
        write(staging, files)


def test_a_new_folder_gets_the_files_and_a_manifest(tmp_path):
    out = tmp_path / "deep" / "report"
    run(out, {"index.html": "a", "figures/x.png": "b"})
    assert tree(out) == {"index.html": "a", "figures/x.png": "b"}
    assert json.loads((out / MANIFEST).read_text())["files"] == ["figures/x.png", "index.html"]
    assert sorted(p.name for p in tmp_path.iterdir()) == ["deep"]  # no staging folder left


def test_a_foreign_folder_is_refused_and_left_alone(tmp_path):
    out = tmp_path / "mine"
    write(out, {"index.html": "my own page", "thesis.tex": "years of work"})
    with pytest.raises(OutputError, match="not written by lle-service"):
        run(out, {"index.html": "report"})
    assert tree(out) == {"index.html": "my own page", "thesis.tex": "years of work"}


def test_a_second_run_replaces_only_its_own_files(tmp_path):
    out = tmp_path / "report"
    run(out, {"index.html": "v1", "figures/old.png": "o", "figures/keep.png": "k1",
              "stale/only.png": "s"})
    write(out, {"notes.txt": "mine", "figures/mine.png": "mine too"})
    run(out, {"index.html": "v2", "figures/keep.png": "k2"})
    assert tree(out) == {"index.html": "v2", "figures/keep.png": "k2", "notes.txt": "mine",
                         "figures/mine.png": "mine too"}
    assert not (out / "stale").exists()  # emptied by removing our file
    assert json.loads((out / MANIFEST).read_text())["files"] == ["figures/keep.png",
                                                                "index.html"]


def test_a_file_it_did_not_write_is_never_overwritten(tmp_path):
    out = tmp_path / "report"
    run(out, {"index.html": "v1"})
    write(out, {"figures/x.png": "the user's"})
    with pytest.raises(OutputError, match="did not write"):
        run(out, {"index.html": "v2", "figures/x.png": "ours"})
    assert tree(out) == {"index.html": "v1", "figures/x.png": "the user's"}


def test_a_manifest_pointing_outside_or_a_symlink_is_refused(tmp_path):
    victim = tmp_path / "victim.txt"
    victim.write_text("keep me")
    out = tmp_path / "report"
    run(out, {"index.html": "v1"})
    (out / MANIFEST).write_text(json.dumps({"files": ["../victim.txt"]}))
    with pytest.raises(OutputError, match="outside the folder"):
        run(out, {"index.html": "v2"})
    assert victim.read_text() == "keep me"

    out2 = tmp_path / "report2"
    run(out2, {"index.html": "v1"})
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    os.symlink(elsewhere, out2 / "figures")
    with pytest.raises(OutputError, match="did not write"):
        run(out2, {"index.html": "v2", "figures/x.png": "ours"})
    assert list(elsewhere.iterdir()) == []


def test_a_failed_command_changes_nothing(tmp_path):
    out = tmp_path / "report"
    run(out, {"index.html": "v1"})
    with pytest.raises(RuntimeError):
        with staged_output(out, "report") as staging:
            write(staging, {"index.html": "half"})
            raise RuntimeError("the report failed")
    assert tree(out) == {"index.html": "v1"}
    assert sorted(p.name for p in tmp_path.iterdir()) == ["report"]


def _dead_uri() -> str:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return f"http://127.0.0.1:{s.getsockname()[1]}"


@pytest.mark.parametrize("argv", [
    ["report", "--experiment", "x", "--tracking-uri", "TRACKING"],
    ["attention", "no-such-checkpoint"],
])
def test_an_out_path_that_is_a_file_is_one_line_before_any_work(tmp_path, capsys, argv):
    target = tmp_path / "results.csv"
    target.write_text("precious")
    argv = [_dead_uri() if a == "TRACKING" else a for a in argv] + ["--out", str(target)]
    assert main(argv) == 2
    err = capsys.readouterr().err.strip().splitlines()
    # One line about --out: neither the tracking server (down) nor the checkpoint
    # (missing) was looked at.
    assert len(err) == 1 and "is a file" in err[0], err
    assert target.read_text() == "precious"
    with pytest.raises(OutputError):
        check_out_dir(target)


@pytest.mark.integration
def test_report_into_an_existing_folder(mlflow_server, tmp_path, capsys):
    from mlflow.entities import Metric
    from mlflow.tracking import MlflowClient

    client = MlflowClient(tracking_uri=mlflow_server)
    exp_id = client.create_experiment("outdir-report")
    for seed in (0, 1):
        run_id = client.create_run(exp_id, run_name=f"s{seed}", tags={
            "env": "EnvA", "method": "sac", "seed": str(seed)}).info.run_id
        client.log_batch(run_id, metrics=[
            Metric(key, float(s + seed), 1_700_000_000_000 + s, s)
            for key in ("train/episode_return_mean", "eval/episode_return_mean")
            for s in range(100, 1001, 100)])
        client.set_terminated(run_id, status="FINISHED")
    args = ["report", "--experiment", "outdir-report", "--tracking-uri", mlflow_server,
            "--no-checkpoints", "--bootstrap-reps", "10"]

    foreign = tmp_path / "foreign"
    write(foreign, {"index.html": "someone's page", "data.csv": "1,2"})
    assert main([*args, "--out", str(foreign)]) == 2
    assert "not written by lle-service" in capsys.readouterr().err
    assert tree(foreign) == {"index.html": "someone's page", "data.csv": "1,2"}

    out = tmp_path / "report"
    assert main([*args, "--out", str(out), "--no-log"]) == 0
    first = set(tree(out))
    assert "index.html" in first and any(f.startswith("figures/") for f in first)
    write(out, {"my_notes.md": "keep"})
    assert main([*args, "--out", str(out)]) == 0
    assert tree(out)["my_notes.md"] == "keep" and set(tree(out)) == first | {"my_notes.md"}
    assert f"wrote {out / 'index.html'}" in capsys.readouterr().out
    # The report run (in the experiment's `-reports` sibling) holds the report's files only,
    # not the user's.
    reports = client.get_experiment_by_name("outdir-report-reports")
    report_run = client.search_runs([reports.experiment_id],
                                    "tags.`lle_service.report` = '1'")[0]
    logged = {a.path for a in client.list_artifacts(report_run.info.run_id, "report")}
    assert "report/index.html" in logged and "report/my_notes.md" not in logged
