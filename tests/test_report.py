"""`lle-service report` against a real MLflow server: synthetic runs with known metrics (the
expected curves, final scores, rliable estimates, sensitivity and compute medians are
computed here independently), excluded runs, errors, and one report on real checkpoints."""

from __future__ import annotations

import csv
import math
import re
import statistics
import struct
from pathlib import Path

import numpy as np
import pytest
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient
from rliable import library as rly
from rliable import metrics as rly_metrics

from lle_service.cli import main

pytestmark = pytest.mark.integration

GRID_POINTS = 40
REPS = 300
EXPERIMENT = "report-synthetic"
#: (method, env) -> slope: return = env_scale * step / slope + offset[seed].
SLOPES = {"sac_lle": 100.0, "sac": 200.0, "concat": 150.0}
ENV_SCALE = {"EnvA": 1.0, "EnvB": 3.0}
OFFSETS = {"sac_lle": {0: -1.0, 1: 0.0, 2: 2.5}, "sac": {0: -30.0, 1: 0.0, 2: 60.0},
           "concat": {0: 5.0, 1: -5.0}}
#: Each seed logs on its own schedule: different first steps, strides and last steps.
STEPS = {0: list(range(500, 10_001, 500)), 1: list(range(700, 9_801, 700)),
         2: list(range(900, 9_901, 900))}
METHOD_ENVS = {"sac_lle": ("EnvA", "EnvB"), "sac": ("EnvA", "EnvB"), "concat": ("EnvA",)}
GPU_RUN = ("EnvA", "sac", 2)  # the one run that records a GPU


def synthetic_return(method: str, env: str, seed: int, step: float) -> float:
    return ENV_SCALE[env] * step / SLOPES[method] + OFFSETS[method][seed]


def synthetic_success(seed: int, step: float) -> float:
    return step / 20_000 + 0.01 * seed


def throughput(seed: int, i: int) -> tuple[float, float]:
    """(env steps/s, updates/s) of iteration i: iteration 0 is the warm-up (no updates)."""
    if i == 0:
        return 1000.0, 0.0
    return 100.0 * (seed + 1) + 7 * (i % 5), 10.0 * (seed + 1) + (i % 3)


def hardware(env: str, method: str, seed: int) -> dict[str, str]:
    gpu = "NVIDIA H100 80GB HBM3" if (env, method, seed) == GPU_RUN else "none"
    return {"hardware.cpu": "Test CPU @ 2GHz", "hardware.gpu": gpu, "hardware.cpu_count": "2"}


def log_run(client: MlflowClient, experiment_id: str, *, env: str, method: str, seed: int,
            points: dict[str, list[tuple[int, float]]], params: dict[str, str] | None = None,
            status: str | None = "FINISHED", extra_tags: dict[str, str] | None = None) -> str:
    tags = {"env": env, "method": method, "seed": str(seed), "protocol": "default",
            **hardware(env, method, seed), **(extra_tags or {})}
    run = client.create_run(experiment_id, run_name=f"{env}-{method}-s{seed}", tags=tags)
    run_id = run.info.run_id
    base = {"env.name": env, "method": method, "seed": str(seed), "protocol.batch_size": "256",
            "tracking.run_name": f"{env}-{method}-s{seed}-{run_id[:6]}"}
    client.log_batch(run_id, params=[Param(k, v) for k, v in {**base, **(params or {})}.items()])
    rows = [Metric(key, value, 1_700_000_000_000 + i, step)
            for key, series in points.items() for i, (step, value) in enumerate(series)]
    client.log_batch(run_id, metrics=rows)
    if status is not None:
        client.set_terminated(run_id, status=status)
    return run_id


def training_points(method: str, env: str, seed: int) -> dict[str, list[tuple[int, float]]]:
    steps = STEPS[seed]
    points = {
        "train/episode_return_mean": [(s, synthetic_return(method, env, seed, s)) for s in steps],
        "perf/env_steps_per_s": [(s, throughput(seed, i)[0]) for i, s in enumerate(steps)],
        "perf/updates_per_s": [(s, throughput(seed, i)[1]) for i, s in enumerate(steps)],
    }
    if env == "EnvA" and method == "sac_lle":
        points["train/success_rate"] = [(s, synthetic_success(seed, s)) for s in steps]
    return points


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def png_size(path: Path) -> tuple[int, int]:
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    assert data[12:16] == b"IHDR"
    return struct.unpack(">II", data[16:24])


def assert_sensible_png(path: Path) -> None:
    width, height = png_size(path)
    assert width >= 400 and height >= 250, (path, width, height)
    assert path.stat().st_size > 10_000, path


@pytest.fixture(scope="module")
def synthetic(mlflow_server, tmp_path_factory):
    """The synthetic experiment (plus a FAILED and a RUNNING run with absurd values) and
    one report of it, logged to MLflow."""
    client = MlflowClient(tracking_uri=mlflow_server)
    exp_id = client.create_experiment(EXPERIMENT)
    for method, envs in METHOD_ENVS.items():
        for env in envs:
            for seed in OFFSETS[method]:
                log_run(client, exp_id, env=env, method=method, seed=seed,
                        points=training_points(method, env, seed))
    absurd = {"train/episode_return_mean": [(s, 1e6) for s in range(100, 20_001, 100)]}
    failed = log_run(client, exp_id, env="EnvA", method="sac_lle", seed=3, points=absurd,
                     status="FAILED")
    running = log_run(client, exp_id, env="EnvB", method="sac", seed=3, points=absurd,
                      status=None)
    out = tmp_path_factory.mktemp("report") / "synthetic"
    code = main(["report", "--experiment", EXPERIMENT, "--tracking-uri", mlflow_server,
                 "--out", str(out), "--grid-points", str(GRID_POINTS),
                 "--bootstrap-reps", str(REPS), "--no-checkpoints"])
    assert code == 0
    return {"uri": mlflow_server, "out": out, "client": client, "experiment_id": exp_id,
            "failed": failed, "running": running}


def test_curves_csv_has_the_means_and_standard_errors_at_the_grid_points(synthetic):
    rows = read_csv(synthetic["out"] / "tables" / "curves.csv")
    grid = np.linspace(500, 10_000, GRID_POINTS)  # earliest first, latest last logged step
    for env in ("EnvA", "EnvB"):
        for method in ("sac_lle", "sac"):
            got = [r for r in rows if r["env"] == env and r["variant"] == method
                   and r["metric"] == "train/episode_return_mean"]
            assert [float(r["step"]) for r in got] == pytest.approx(list(grid))
            for row, step in zip(got, grid):
                covering = [s for s in OFFSETS[method] if STEPS[s][0] <= step <= STEPS[s][-1]]
                assert int(row["n"]) == len(covering)
                offsets = [OFFSETS[method][s] for s in covering]
                expected = ENV_SCALE[env] * step / SLOPES[method] + statistics.mean(offsets)
                assert float(row["mean"]) == pytest.approx(expected, rel=1e-9)
                if len(covering) > 1:
                    se = statistics.stdev(offsets) / math.sqrt(len(offsets))
                    assert float(row["se"]) == pytest.approx(se, rel=1e-9)
                else:
                    assert row["se"] == ""
    success = [r for r in rows if r["metric"] == "train/success_rate"]
    assert {(r["env"], r["variant"]) for r in success} == {("EnvA", "sac_lle")}
    last = success[-1]
    assert float(last["step"]) == 10_000 and int(last["n"]) == 1
    assert float(last["mean"]) == pytest.approx(synthetic_success(0, 10_000))


def expected_scores() -> dict[tuple[str, str, int], float]:
    """Min-max normalised scores at the final budget 9,800 (the smallest last step)."""
    raw = {(m, env, s): synthetic_return(m, env, s, 9_800)
           for m, envs in METHOD_ENVS.items() for env in envs for s in OFFSETS[m]}
    out = {}
    for env in ENV_SCALE:
        values = [v for (m, e, s), v in raw.items() if e == env]
        lo, hi = min(values), max(values)
        out.update({k: (v - lo) / (hi - lo) for k, v in raw.items() if k[1] == env})
    return out


def matrix(method: str, envs: tuple[str, ...]) -> np.ndarray:
    scores = expected_scores()
    return np.array([[scores[(method, env, s)] for env in envs] for s in sorted(OFFSETS[method])])


def test_final_scores_are_taken_at_the_common_budget(synthetic):
    rows = read_csv(synthetic["out"] / "tables" / "final_scores.csv")
    scores = expected_scores()
    assert len(rows) == len(scores)
    for row in rows:
        key = (row["method"], row["env"], int(row["seed"]))
        assert float(row["budget_step"]) == 9_800
        assert float(row["score"]) == pytest.approx(
            synthetic_return(*key[:2], key[2], 9_800), rel=1e-9)
        assert float(row["normalized_score"]) == pytest.approx(scores[key], rel=1e-9, abs=1e-12)


def test_iqm_and_mean_cis_match_rliable_called_directly(synthetic):
    rows = {r["variant"]: r for r in read_csv(synthetic["out"] / "tables" / "aggregates.csv")}
    assert set(rows) == {"sac_lle", "sac", "concat"}
    for method, envs in METHOD_ENVS.items():
        np.random.seed(0)  # rliable draws its bootstrap indices from numpy's global RNG
        points, intervals = rly.get_interval_estimates(
            {method: matrix(method, envs)},
            lambda x: np.array([rly_metrics.aggregate_iqm(x), rly_metrics.aggregate_mean(x)]),
            reps=REPS)
        row = rows[method]
        assert int(row["envs"]) == len(envs) and int(row["seeds"]) == len(OFFSETS[method])
        got = [float(row[k]) for k in ("iqm", "mean", "iqm_ci_low", "mean_ci_low",
                                       "iqm_ci_high", "mean_ci_high")]
        want = [*points[method], *intervals[method][0], *intervals[method][1]]
        assert got == pytest.approx(want, rel=1e-9, abs=1e-12)
    assert float(rows["sac"]["iqm_ci_low"]) < float(rows["sac"]["iqm_ci_high"])


def test_probability_of_improvement_matches_rliable(synthetic):
    rows = read_csv(synthetic["out"] / "tables" / "probability_of_improvement.csv")
    assert {(r["x"], r["y"]) for r in rows} == {("sac_lle", "sac"), ("sac_lle", "concat")}
    for row in rows:
        envs = METHOD_ENVS[row["y"]]
        x, y = matrix("sac_lle", envs), matrix(row["y"], envs)
        np.random.seed(0)
        points, intervals = rly.get_interval_estimates(
            {"p": [x, y]},
            lambda a, b: np.array([rly_metrics.probability_of_improvement(a, b)]), reps=REPS)
        got = [float(row[k]) for k in ("probability_of_improvement", "ci_low", "ci_high")]
        assert got == pytest.approx([points["p"][0], *intervals["p"][:, 0]], rel=1e-9)
    vs_sac = next(r for r in rows if r["y"] == "sac")
    # EnvA: sac_lle's finals (97, 98, 100.5) beat 6 of the 9 pairs with sac's (19, 49, 109);
    # EnvB: (293, 294, 296.5) beat all of (117, 147, 207). rliable averages over envs.
    assert float(vs_sac["probability_of_improvement"]) == pytest.approx((6 / 9 + 1) / 2)


def test_failed_and_running_runs_are_listed_and_not_averaged(synthetic):
    rows = {r["run_id"]: r for r in read_csv(synthetic["out"] / "tables" / "runs.csv")}
    assert rows[synthetic["failed"]]["included"] == "no"
    assert rows[synthetic["failed"]]["reason"] == "status FAILED"
    assert rows[synthetic["running"]]["included"] == "no"
    assert rows[synthetic["running"]]["reason"] == "status RUNNING"
    assert sum(r["included"] == "yes" for r in rows.values()) == 14
    page = (synthetic["out"] / "index.html").read_text()
    assert synthetic["failed"] in page and synthetic["running"] in page
    assert "status FAILED" in page and "status RUNNING" in page
    curves = read_csv(synthetic["out"] / "tables" / "curves.csv")
    assert max(float(r["mean"]) for r in curves if r["mean"]) < 1000  # no 1e6 averaged in
    assert max(int(r["n"]) for r in curves) == 3


def test_figures_are_valid_pngs_embedded_by_relative_path(synthetic):
    out = synthetic["out"]
    figures = out / "figures"
    expected = [
        "curves_EnvA_train_episode_return_mean.png", "curves_EnvB_train_episode_return_mean.png",
        "curves_EnvA_train_success_rate.png", "ablations_EnvA.png", "aggregates.png",
        "probability_of_improvement.png",
    ]
    for name in expected:
        assert_sensible_png(figures / name)
    assert not (figures / "ablations_EnvB.png").exists()  # no ablated method on EnvB
    assert not (figures / "curves_EnvB_train_success_rate.png").exists()
    page = (out / "index.html").read_text()
    sources = re.findall(r'<img src="([^"]+)"', page)
    assert {f"figures/{name}" for name in expected} <= set(sources)
    for src in sources:
        assert not src.startswith(("/", "http")) and (out / src).is_file(), src


def test_report_is_logged_as_a_report_run_in_the_experiment(synthetic):
    client = synthetic["client"]
    runs = client.search_runs([synthetic["experiment_id"]],
                              filter_string="tags.`lle_service.report` = '1'")
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    run_id = runs[0].info.run_id
    logged = {a.path for a in client.list_artifacts(run_id, "report")}
    assert {"report/index.html", "report/figures", "report/tables"} <= logged
    tables = {a.path for a in client.list_artifacts(run_id, "report/tables")}
    assert "report/tables/curves.csv" in tables


def test_a_second_report_ignores_the_report_run(synthetic, tmp_path, capsys):
    code = main(["report", "--experiment", EXPERIMENT, "--tracking-uri", synthetic["uri"],
                 "--out", str(tmp_path / "again"), "--bootstrap-reps", "10",
                 "--no-checkpoints", "--no-log"])
    assert code == 0
    assert "14 run(s) averaged in" in capsys.readouterr().out
    runs = read_csv(tmp_path / "again" / "tables" / "runs.csv")
    assert len(runs) == 16  # 14 finished + failed + running; the report run is not a run


def test_compute_table_has_the_medians_and_the_hardware(synthetic):
    rows = read_csv(synthetic["out"] / "tables" / "compute.csv")
    by_key = {(r["env"], r["method"], r["gpu"]): r for r in rows}
    assert len(rows) == 6  # (EnvA, EnvB) x (sac_lle, sac) + concat on EnvA, + the GPU run

    def run_medians(seed: int) -> tuple[float, float]:
        training = [throughput(seed, i) for i in range(1, len(STEPS[seed]))]
        return (statistics.median(t[0] for t in training),
                statistics.median(t[1] for t in training))

    for (env, method, gpu), row in by_key.items():
        seeds = [s for s in OFFSETS[method]
                 if (gpu != "none") == ((env, method, s) == GPU_RUN)]
        assert int(row["runs"]) == len(seeds)
        assert float(row["env_steps_per_s_median"]) == pytest.approx(
            statistics.median(run_medians(s)[0] for s in seeds))
        assert float(row["updates_per_s_median"]) == pytest.approx(
            statistics.median(run_medians(s)[1] for s in seeds))
        assert row["cpu"] == "Test CPU @ 2GHz" and row["cpu_count"] == "2"
    assert ("EnvA", "sac", "NVIDIA H100 80GB HBM3") in by_key


def test_sensitivity_of_a_sweep_has_the_per_value_means(mlflow_server, tmp_path):
    client = MlflowClient(tracking_uri=mlflow_server)
    exp_id = client.create_experiment("report-sensitivity")
    windows, eps_values, seeds = (3, 5, 7), ("1e-10", "1e-06"), (0, 1)

    def final(window: int, eps: str, seed: int, step: int) -> float:
        return step / 100 * (1 + window / 10) + math.log10(float(eps)) + seed

    for window in windows:
        for eps in eps_values:
            for seed in seeds:
                points = {"train/episode_return_mean":
                          [(s, final(window, eps, seed, s)) for s in range(1000, 5001, 1000)]}
                log_run(client, exp_id, env="EnvS", method="sac_lle", seed=seed, points=points,
                        params={"lle.window": str(window), "lle.eps_z": eps},
                        extra_tags={"sweep_id": "sens-0001"})
    out = tmp_path / "sens"
    assert main(["report", "--sweep-id", "sens-0001", "--tracking-uri",
                 mlflow_server, "--out", str(out), "--bootstrap-reps", "10",
                 "--no-checkpoints", "--no-log"]) == 0
    rows = read_csv(out / "tables" / "sensitivity.csv")
    assert {r["param"] for r in rows} == {"lle.window", "lle.eps_z"}  # not seed/tracking.*
    window_rows = [r for r in rows if r["param"] == "lle.window"]
    assert [r["value"] for r in window_rows] == ["3", "5", "7"]
    for row in window_rows:
        values = [final(int(row["value"]), e, s, 5000) for e in eps_values for s in seeds]
        assert int(row["runs"]) == 4
        assert float(row["mean"]) == pytest.approx(statistics.mean(values))
        assert float(row["se"]) == pytest.approx(statistics.stdev(values) / 2)
    eps_rows = [r for r in rows if r["param"] == "lle.eps_z"]
    assert [r["value"] for r in eps_rows] == ["1e-10", "1e-06"]  # numeric order
    for row in eps_rows:
        values = [final(w, row["value"], s, 5000) for w in windows for s in seeds]
        assert float(row["mean"]) == pytest.approx(statistics.mean(values))
    assert_sensible_png(out / "figures" / "sensitivity_EnvS.png")
    finals = read_csv(out / "tables" / "final_scores.csv")
    assert len(finals) == 12  # the sweep's runs only
    variants = {r["variant"] for r in finals}
    assert "sac_lle [lle.eps_z=1e-10, lle.window=3]" in variants and len(variants) == 6


def test_an_experiment_without_runs_is_a_clear_error(mlflow_server, tmp_path, capsys):
    MlflowClient(tracking_uri=mlflow_server).create_experiment("report-empty")
    code = main(["report", "--experiment", "report-empty", "--tracking-uri", mlflow_server,
                 "--out", str(tmp_path / "r"), "--no-log"])
    err = capsys.readouterr().err
    assert code != 0
    assert "report-empty" in err and mlflow_server in err and "no runs" in err
    assert not (tmp_path / "r").exists()
    code = main(["report", "--experiment", "report-missing", "--tracking-uri", mlflow_server,
                 "--no-log"])
    err = capsys.readouterr().err
    assert code != 0 and "no experiment named 'report-missing'" in err and mlflow_server in err


def test_report_from_checkpoints_draws_attention_and_local_reconstruction_error(
    ray_local, mlflow_server, in_tmp_cwd
):
    from lle_service.config import Experiment
    from lle_service.orchestration.training import train

    for method in ("sac", "sac_lle"):
        experiment = Experiment.model_validate({
            "env": "Pendulum-v1", "method": method, "seed": 0,
            "protocol": {"preset": "default", "learning_starts": 200, "batch_size": 32,
                         "lle_batch_size": 64},
            "sac": {"feature_dim": 8, "encoder_hidden": [16], "actor_hidden": [16],
                    "critic_hidden": [16]},
            "lle": {"token_size": 2, "n_max_w": 10, "n_max_z": 5, "update_interval": 50},
            "stop": {"env_steps": 300},
            "eval": {"interval_env_steps": 0, "episodes": 1},
            "tracking": {"experiment": "report-checkpoints", "log_every_env_steps": 100},
        })
        train(experiment, tracking_uri=mlflow_server, progress=None)
    out = in_tmp_cwd / "report"
    assert main(["report", "--experiment", "report-checkpoints", "--tracking-uri", mlflow_server,
                 "--out", str(out), "--episodes", "1", "--bootstrap-reps", "10"]) == 0
    figures = out / "figures"
    assert_sensible_png(figures / "local_reconstruction_error_Pendulum-v1.png")
    for stage in ("early", "middle", "late", "stages"):
        assert_sensible_png(figures / "attention_Pendulum-v1" / f"attention_{stage}.png")
    errors = read_csv(out / "tables" / "local_reconstruction_error.csv")
    per_method = {m: [float(r["error"]) for r in errors if r["method"] == m]
                  for m in ("sac", "sac_lle")}
    assert all(len(v) == 200 for v in per_method.values())  # one 200-step Pendulum episode
    assert all(math.isfinite(e) and e >= 0 for v in per_method.values() for e in v)
    client = MlflowClient(tracking_uri=mlflow_server)
    exp_id = client.get_experiment_by_name("report-checkpoints").experiment_id
    report_run = client.search_runs([exp_id], "tags.`lle_service.report` = '1'")[0]
    logged = {a.path for a in client.list_artifacts(report_run.info.run_id, "report/figures")}
    assert "report/figures/local_reconstruction_error_Pendulum-v1.png" in logged
    assert "report/figures/attention_Pendulum-v1" in logged
