"""`lle-service report` against a real MLflow server: synthetic runs with known metrics. The
expected curves, final scores, normalised scores, IQM (a trimmed mean written here), median,
mean, optimality gap, their stratified-bootstrap CIs (a bootstrap written here in numpy),
performance profiles, IQM sample-efficiency curves and probabilities of improvement are
computed independently in this file, never by calling rliable the way the report does.
Also: the report refuses min-max self-normalisation, marks n < 5, prints and checks
provenance, writes PNG + SVG figures; and one report on real checkpoints."""

from __future__ import annotations

import csv
import html
import json
import math
import re
import statistics
import struct
from pathlib import Path

import numpy as np
import pytest
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from lle_service.cli import main
from lle_service.report import sections

pytestmark = pytest.mark.integration

GRID_POINTS = 40
#: Bootstrap replicates of the synthetic report. rliable resamples in a Python loop (the
#: report's main cost: 2,000 took ~55 s here); at 500 the Monte-Carlo error of a 95%
#: percentile CI endpoint is ~3% of the CI's width, well inside `assert_ci_close`'s 15%.
REPS = 500
EXPERIMENT = "report-synthetic"
COMMIT = "1" * 40
VERSIONS = {"torch": "2.13.0+cpu", "ray": "2.60.0", "mlflow": "3.18.0", "robosuite": "1.5.2",
            "mujoco": "3.9.0", "gymnasium": "1.2.2", "numpy": "1.26.4"}
#: eval return = SCALE[env] * (step / SLOPE[method] + OFFSET[method][seed]).
SCALE = {"EnvA": 1.0, "EnvB": 10.0, "EnvC": 3.0}
SLOPE = {"sac_lle": 200.0, "sac": 250.0, "concat": 300.0, "sac_recon": 220.0}
OFFSETS = {"sac_lle": {0: -3.0, 1: 0.0, 2: 1.0, 3: 2.0, 4: 12.0},
           "sac": {0: -15.0, 1: -2.0, 2: 0.0, 3: 3.0, 4: 14.0},
           "concat": {0: 20.0, 1: -20.0},
           "sac_recon": {0: -30.0, 1: -18.0, 2: 1.0, 3: 5.0, 4: 6.0}}
METHOD_ENVS = {"sac_lle": ("EnvA", "EnvB", "EnvC"), "sac": ("EnvA", "EnvB", "EnvC"),
               "concat": ("EnvA",), "sac_recon": ("EnvA", "EnvB")}
#: Included runs: 5 seeds x 3 envs (sac_lle, sac), 2 x 1 (concat), 5 x 2 (sac_recon).
INCLUDED = 42
#: Fixed references of the test table (EnvC has none: raw scores only).
REFERENCES = {"EnvA": (-10.0, 90.0), "EnvB": (0.0, 2000.0)}
#: The upper references' kinds and sources: one of each kind, so the page's text is checked
#: for both (the kind changes the wording, never the arithmetic).
UPPER_KINDS = {"EnvA": ("maximum", "test reference"),
               "EnvB": ("published", "published: a test agent's score, 1M steps")}
HORIZON = 100
EVAL_STEPS = [2000, 4000, 6000, 8000, 10_000]
EXTRA_EVAL = ("sac", 2, 5000)  # one run also evaluated at step 5,000
BUDGET = 10_000
GPU_RUN = ("EnvA", "sac", 2)  # the one run that records a GPU


def eval_return(method: str, env: str, seed: int, step: float) -> float:
    return SCALE[env] * (step / SLOPE[method] + OFFSETS[method][seed])


def train_return(method: str, env: str, seed: int, step: float) -> float:
    return SCALE[env] * step / (2 * SLOPE[method]) + OFFSETS[method][seed]


def train_steps(seed: int) -> list[int]:
    """Each seed logs its training metrics on its own schedule."""
    return list(range(500 + 100 * seed, 10_001, 500 + 100 * seed))


def success(seed: int, step: float) -> float:
    return step / 20_000 + 0.01 * seed


def throughput(seed: int, i: int) -> tuple[float, float]:
    """(env steps/s, updates/s) of iteration i: iteration 0 is the warm-up (no updates)."""
    if i == 0:
        return 1000.0, 0.0
    return 100.0 * (seed + 1) + 7 * (i % 5), 10.0 * (seed + 1) + (i % 3)


def provenance(commit: str = COMMIT, **versions: str) -> dict[str, str]:
    return {"provenance.git_commit": commit, "provenance.git_dirty": "false",
            **{f"version.{k}": v for k, v in {**VERSIONS, **versions}.items()}}


def log_run(client: MlflowClient, experiment_id: str, *, env: str, method: str, seed: int,
            points: dict[str, list[tuple[int, float]]], params: dict[str, str] | None = None,
            status: str | None = "FINISHED", tags: dict[str, str] | None = None) -> str:
    gpu = "NVIDIA H100 80GB HBM3" if (env, method, seed) == GPU_RUN else "none"
    all_tags = {"env": env, "method": method, "seed": str(seed), "protocol": "default",
                "hardware.cpu": "Test CPU @ 2GHz", "hardware.gpu": gpu,
                "hardware.cpu_count": "2", **provenance(), **(tags or {})}
    run = client.create_run(experiment_id, run_name=f"{env}-{method}-s{seed}", tags=all_tags)
    run_id = run.info.run_id
    base = {"env.name": env, "method": method, "seed": str(seed), "protocol.batch_size": "256",
            "protocol.horizon": str(HORIZON),
            "tracking.run_name": f"{env}-{method}-s{seed}-{run_id[:6]}"}
    client.log_batch(run_id, params=[Param(k, v) for k, v in {**base, **(params or {})}.items()])
    rows = [Metric(key, value, 1_700_000_000_000 + i, step)
            for key, series in points.items() for i, (step, value) in enumerate(series)]
    for i in range(0, len(rows), 1000):
        client.log_batch(run_id, metrics=rows[i:i + 1000])
    if status is not None:
        client.set_terminated(run_id, status=status)
    return run_id


def eval_steps(method: str, seed: int) -> list[int]:
    extra = [EXTRA_EVAL[2]] if (method, seed) == EXTRA_EVAL[:2] else []
    return sorted(EVAL_STEPS + extra)


def run_points(method: str, env: str, seed: int) -> dict[str, list[tuple[int, float]]]:
    steps = train_steps(seed)
    points = {
        "eval/episode_return_mean": [(s, eval_return(method, env, seed, s))
                                     for s in eval_steps(method, seed)],
        "train/episode_return_mean": [(s, train_return(method, env, seed, s)) for s in steps],
        "perf/env_steps_per_s": [(s, throughput(seed, i)[0]) for i, s in enumerate(steps)],
        "perf/updates_per_s": [(s, throughput(seed, i)[1]) for i, s in enumerate(steps)],
    }
    if env == "EnvA" and method == "sac_lle":
        points["eval/success_rate"] = [(s, success(seed, s)) for s in EVAL_STEPS]
    return points


def reference_table(path: Path, references: dict[str, tuple[float, float]]) -> Path:
    entries = [{"env": env, "horizon": HORIZON, "options": {},
                "random": {"return_mean": lo, "return_std": 1.0, "returns": [lo],
                           "success_rate": None, "episodes": 1, "seed": 0,
                           "episode_length": HORIZON},
                "upper": {"value": hi, "kind": UPPER_KINDS[env][0],
                          "source": UPPER_KINDS[env][1]}, "measured": {}}
               for env, (lo, hi) in references.items()]
    path.write_text(json.dumps({"format": 1, "entries": entries}))
    return path


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


def png_info(path: Path) -> tuple[int, int, float]:
    """(width, height, dpi) of a PNG (dpi from its pHYs chunk)."""
    data = path.read_bytes()
    assert data[:8] == b"\x89PNG\r\n\x1a\n", f"{path} is not a PNG"
    width, height = struct.unpack(">II", data[16:24])
    i = data.find(b"pHYs")
    assert i > 0, f"{path} records no resolution"
    per_metre = struct.unpack(">I", data[i + 4:i + 8])[0]
    return width, height, per_metre * 0.0254


def assert_figure(png: Path) -> None:
    """A 150 dpi PNG of a sensible size with its SVG beside it, both small."""
    width, height, dpi = png_info(png)
    assert width >= 400 and height >= 250, (png, width, height)
    assert round(dpi) == 150, (png, dpi)
    svg = png.with_suffix(".svg")
    assert svg.read_text().lstrip().startswith("<?xml"), svg
    assert 10_000 < png.stat().st_size < 400_000, png
    assert svg.stat().st_size < 400_000, svg


# ---- the independent computations ------------------------------------------------------


def trimmed_mean(values: np.ndarray) -> np.ndarray:
    """IQM: per leading index (or of the whole array if 2-D), sort the runs x tasks values,
    drop floor(25%) at each end, average the rest."""
    x = np.asarray(values, dtype=float)
    x = np.sort(x.reshape(-1, x.shape[-2] * x.shape[-1]) if x.ndim == 3 else x.reshape(1, -1))
    k = int(0.25 * x.shape[1])
    out = x[:, k:x.shape[1] - k].mean(axis=1)
    return out if np.ndim(values) == 3 else float(out[0])


def aggregates(matrix: np.ndarray) -> dict[str, np.ndarray]:
    """IQM, median and mean of per-task means, optimality gap, of a (runs x tasks) matrix
    or of each matrix of a [reps, runs, tasks] stack."""
    task_means = matrix.mean(axis=-2)
    return {"iqm": trimmed_mean(matrix), "median": np.median(task_means, axis=-1),
            "mean": task_means.mean(axis=-1),
            "optimality_gap": 1.0 - np.minimum(matrix, 1.0).mean(axis=(-2, -1))}


def stratified_resamples(matrix: np.ndarray, reps: int, rng: np.random.Generator) -> np.ndarray:
    """[reps, runs, tasks]: runs drawn with replacement within each task, independently."""
    n, m = matrix.shape[:2]
    rows = rng.integers(0, n, size=(reps, n, m))
    return matrix[rows, np.arange(m)]


def percentile_ci(values: np.ndarray) -> tuple[float, float]:
    return float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5))


def bootstrap_ci(matrix: np.ndarray, stat, reps: int = 20_000, seed: int = 123) -> tuple[float, float]:
    """95% percentile CI of ``stat`` (vectorised over a [reps, runs, tasks] stack)."""
    return percentile_ci(stat(stratified_resamples(matrix, reps, np.random.default_rng(seed))))


def improvement(x: np.ndarray, y: np.ndarray) -> np.ndarray:
    """Per task the fraction of (x run, y run) pairs with x > y (ties 1/2), averaged over
    tasks; x, y: (runs x tasks) or [reps, runs, tasks]."""
    a, b = x[..., :, None, :], y[..., None, :, :]
    per_task = ((a > b).sum(axis=(-3, -2)) + 0.5 * (a == b).sum(axis=(-3, -2))) / (
        x.shape[-2] * y.shape[-2])
    return per_task.mean(axis=-1)


def improvement_ci(x: np.ndarray, y: np.ndarray, reps: int = 20_000) -> tuple[float, float]:
    rng = np.random.default_rng(7)
    return percentile_ci(improvement(stratified_resamples(x, reps, rng),
                                     stratified_resamples(y, reps, rng)))


def assert_ci_close(got: tuple[float, float], want: tuple[float, float]) -> None:
    """Two bootstrap CIs of the same statistic agree up to Monte-Carlo error (15% of the
    width): a pooled (unstratified) bootstrap or another interval would not."""
    width = max(want[1] - want[0], 1e-9)
    assert abs(got[0] - want[0]) <= 0.15 * width + 1e-9, (got, want)
    assert abs(got[1] - want[1]) <= 0.15 * width + 1e-9, (got, want)


def normalised(method: str, env: str, seed: int, step: float = BUDGET) -> float:
    lo, hi = REFERENCES[env]
    return (eval_return(method, env, seed, step) - lo) / (hi - lo)


def norm_matrix(method: str, envs: tuple[str, ...], step: float = BUDGET) -> np.ndarray:
    return np.array([[normalised(method, env, s, step) for env in envs]
                     for s in sorted(OFFSETS[method])])


def raw_matrix(method: str, envs: tuple[str, ...]) -> np.ndarray:
    return np.array([[eval_return(method, env, s, BUDGET) for env in envs]
                     for s in sorted(OFFSETS[method])])


# ---- the synthetic report --------------------------------------------------------------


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
                        points=run_points(method, env, seed))
    absurd = {"eval/episode_return_mean": [(s, 1e6) for s in range(100, 20_001, 100)]}
    failed = log_run(client, exp_id, env="EnvA", method="sac_lle", seed=7, points=absurd,
                     status="FAILED")
    running = log_run(client, exp_id, env="EnvB", method="sac", seed=7, points=absurd,
                      status=None)
    root = tmp_path_factory.mktemp("report")
    table = reference_table(root / "references.json", REFERENCES)
    out = root / "synthetic"
    code = main(["report", "--experiment", EXPERIMENT, "--tracking-uri", mlflow_server,
                 "--out", str(out), "--grid-points", str(GRID_POINTS), "--references",
                 str(table), "--bootstrap-reps", str(REPS), "--no-checkpoints"])
    assert code == 0
    return {"uri": mlflow_server, "out": out, "client": client, "experiment_id": exp_id,
            "failed": failed, "running": running, "table": table}


def test_evaluation_curves_are_at_the_evaluated_steps_only(synthetic):
    rows = read_csv(synthetic["out"] / "tables" / "curves.csv")
    for env in ("EnvA", "EnvB"):
        for method in ("sac_lle", "sac"):
            got = [r for r in rows if r["env"] == env and r["variant"] == method
                   and r["metric"] == "eval/episode_return_mean"]
            steps = sorted({s for seed in OFFSETS[method] for s in eval_steps(method, seed)})
            assert [float(r["step"]) for r in got] == steps  # evaluated by some of its runs
            for row in got:
                step = float(row["step"])
                seeds = [s for s in OFFSETS[method] if step in eval_steps(method, s)]
                assert int(row["n"]) == len(seeds)  # never interpolated between evaluations
                values = [eval_return(method, env, s, step) for s in seeds]
                assert float(row["mean"]) == pytest.approx(statistics.mean(values), rel=1e-9)
                if len(seeds) > 1:
                    se = statistics.stdev(values) / math.sqrt(len(values))
                    assert float(row["se"]) == pytest.approx(se, rel=1e-9)
                assert (row["small_n"] == "") == (len(seeds) >= 5)
    at_5000 = [r for r in rows if r["metric"] == "eval/episode_return_mean"
               and float(r["step"]) == 5000 and r["variant"] == "sac"]
    assert all(int(r["n"]) == 1 and "n=1 < 5" in r["small_n"] for r in at_5000)
    success_rows = [r for r in rows if r["metric"] == "eval/success_rate"]
    assert {(r["env"], r["variant"]) for r in success_rows} == {("EnvA", "sac_lle")}
    assert float(success_rows[-1]["mean"]) == pytest.approx(
        statistics.mean(success(s, BUDGET) for s in range(5)))


def test_training_return_is_a_secondary_interpolated_curve(synthetic):
    rows = [r for r in read_csv(synthetic["out"] / "tables" / "curves.csv")
            if r["metric"] == "train/episode_return_mean"]
    first = min(train_steps(s)[0] for s in range(5))
    last = max(train_steps(s)[-1] for s in range(5))
    grid = np.linspace(first, last, GRID_POINTS)
    got = [r for r in rows if r["env"] == "EnvB" and r["variant"] == "sac_lle"]
    assert [float(r["step"]) for r in got] == pytest.approx(
        [g for g in grid if any(train_steps(s)[0] <= g <= train_steps(s)[-1] for s in range(5))])
    for row in got:
        step = float(row["step"])
        covering = [s for s in range(5) if train_steps(s)[0] <= step <= train_steps(s)[-1]]
        assert int(row["n"]) == len(covering)
        expected = statistics.mean(train_return("sac_lle", "EnvB", s, step) for s in covering)
        assert float(row["mean"]) == pytest.approx(expected, rel=1e-9)
    page = (synthetic["out"] / "index.html").read_text()
    assert "train/episode_return_mean (secondary)" in (
        synthetic["out"] / "figures" / "curves_EnvA_train_episode_return_mean.svg").read_text()
    assert "Headline: eval/episode_return_mean" in page


def test_final_scores_are_normalised_by_the_fixed_references(synthetic):
    rows = [r for r in read_csv(synthetic["out"] / "tables" / "final_scores.csv")
            if r["metric"] == "eval/episode_return_mean"]
    assert len(rows) == sum(len(envs) * len(OFFSETS[m]) for m, envs in METHOD_ENVS.items())
    for row in rows:
        method, env, seed = row["method"], row["env"], int(row["seed"])
        assert float(row["budget_step"]) == BUDGET and row["interpolated"] == "no"
        assert float(row["score"]) == pytest.approx(eval_return(method, env, seed, BUDGET))
        if env in REFERENCES:
            assert float(row["normalized_score"]) == pytest.approx(
                normalised(method, env, seed), rel=1e-9)
        else:
            assert row["normalized_score"] == ""  # EnvC: no reference, never normalised
    references = {r["env"]: r for r in read_csv(synthetic["out"] / "tables" / "references.csv")}
    assert float(references["EnvA"]["random_return"]) == -10.0
    assert float(references["EnvB"]["upper_reference"]) == 2000.0
    assert "no reference entry" in references["EnvC"]["note"]
    # The text says what each upper reference is: a maximum return, or a published score
    # with its source.
    assert [references[env]["upper_kind"] for env in ("EnvA", "EnvB")] == ["maximum",
                                                                           "published"]
    assert "above 1 beats the published score" in references["EnvB"]["note"]
    page = html.unescape((synthetic["out"] / "index.html").read_text())
    assert "Not normalised, aggregated only within the env (raw scores): EnvC." in page
    assert ("Here 1 is EnvA: the env's maximum return; EnvB: a published score of a competent "
            "SAC, 2000 (a test agent's score, 1M steps).") in page
    assert ("Normalised: 0 is the random policy, 1 the upper reference (EnvA: the env's "
            "maximum return; EnvB: a published score") in page  # the summary's


def test_per_env_iqm_median_mean_and_cis_match_an_independent_bootstrap(synthetic):
    rows = {(r["env"], r["variant"]): r
            for r in read_csv(synthetic["out"] / "tables" / "final_scores_per_env.csv")}
    for method, envs in METHOD_ENVS.items():
        for env in envs:
            row = rows[(env, method)]
            column = raw_matrix(method, (env,))
            assert int(row["n"]) == len(OFFSETS[method])
            assert float(row["iqm"]) == pytest.approx(trimmed_mean(column), rel=1e-9)
            assert float(row["mean"]) == pytest.approx(column.mean(), rel=1e-9)
            if len(OFFSETS[method]) >= 5:
                assert row["small_n"] == ""
                assert_ci_close((float(row["iqm_ci_low"]), float(row["iqm_ci_high"])),
                                bootstrap_ci(column, trimmed_mean))
            else:
                assert row["small_n"] == "n=2 < 5: CI not meaningful"
    # Five runs with one outlier: the IQM (middle three) is not the mean.
    assert float(rows[("EnvA", "sac_lle")]["iqm"]) == pytest.approx(51.0)
    assert float(rows[("EnvA", "sac_lle")]["mean"]) == pytest.approx(52.4)


def test_aggregates_across_referenced_envs_match_an_independent_computation(synthetic):
    rows = {r["variant"]: r for r in read_csv(synthetic["out"] / "tables" / "aggregates.csv")}
    assert set(rows) == {"sac_lle", "sac", "concat", "sac_recon"}
    for method in ("sac_lle", "sac"):
        row = rows[method]
        assert row["env_names"] == "EnvA EnvB"  # EnvC has no references: not aggregated
        matrix = norm_matrix(method, ("EnvA", "EnvB"))
        want = aggregates(matrix)
        for name, value in want.items():
            assert float(row[name]) == pytest.approx(float(value), rel=1e-9), name
        for name in ("iqm", "mean", "optimality_gap"):
            assert_ci_close((float(row[f"{name}_ci_low"]), float(row[f"{name}_ci_high"])),
                            bootstrap_ci(matrix, lambda m, n=name: aggregates(m)[n]))
        assert row["small_n"] == ""
    # The envs' normalised levels differ (EnvA ~0.6, EnvB ~0.25): a bootstrap pooling the
    # runs of both envs would give a CI about twice as wide; the test above would fail.
    pooled = norm_matrix("sac_lle", ("EnvA", "EnvB")).ravel()[:, None]
    pooled_ci = bootstrap_ci(pooled, trimmed_mean)
    stratified = bootstrap_ci(norm_matrix("sac_lle", ("EnvA", "EnvB")), trimmed_mean)
    assert pooled_ci[1] - pooled_ci[0] > 1.5 * (stratified[1] - stratified[0])
    assert rows["concat"]["small_n"] == "n=2 < 5: CI not meaningful"
    assert rows["concat"]["env_names"] == "EnvA"
    page = (synthetic["out"] / "index.html").read_text()
    assert re.search(r'<tr class="small-n"><td>concat</td>', page)
    svg = (synthetic["out"] / "figures" / "aggregates.svg").read_text()
    assert "concat (n=2 &lt; 5: no CI)" in svg and "<pattern" in svg  # hatched bar
    assert "sac_lle (n=5)" in svg


def test_performance_profile_counts_runs_above_tau(synthetic):
    rows = read_csv(synthetic["out"] / "tables" / "performance_profiles.csv")
    for method in ("sac_lle", "sac"):
        matrix = norm_matrix(method, ("EnvA", "EnvB"))
        got = [r for r in rows if r["variant"] == method]
        assert len(got) == 81
        for row in got[::10]:
            tau = float(row["tau"])
            assert float(row["fraction_above"]) == pytest.approx(float((matrix > tau).mean()))
            assert float(row["ci_low"]) <= float(row["fraction_above"]) <= float(row["ci_high"])
    svg = (synthetic["out"] / "figures" / "performance_profiles.svg").read_text()
    assert "concat (n=2 &lt; 5: no CI)" in svg


def test_iqm_sample_efficiency_curves(synthetic):
    rows = read_csv(synthetic["out"] / "tables" / "sample_efficiency.csv")
    normal = [r for r in rows if r["panel"] == "normalised" and r["variant"] == "sac_lle"]
    assert [float(r["step"]) for r in normal] == EVAL_STEPS  # every run evaluated there
    for row in normal:
        step = float(row["step"])
        matrix = norm_matrix("sac_lle", ("EnvA", "EnvB"), step)
        assert float(row["iqm"]) == pytest.approx(trimmed_mean(matrix), rel=1e-9)
        assert_ci_close((float(row["ci_low"]), float(row["ci_high"])),
                        bootstrap_ci(matrix, trimmed_mean, reps=5000))
    raw = [r for r in rows if r["panel"] == "EnvC (raw)" and r["variant"] == "sac"]
    assert [float(r["step"]) for r in raw] == EVAL_STEPS  # 5,000: not every run evaluated
    for row in raw:
        values = [eval_return("sac", "EnvC", s, float(row["step"])) for s in range(5)]
        assert float(row["iqm"]) == pytest.approx(trimmed_mean(np.array(values)), rel=1e-9)
    for name in ("sample_efficiency_per_env.png", "sample_efficiency_normalised.png"):
        assert_figure(synthetic["out"] / "figures" / name)


def test_probability_of_improvement_matches_pair_counts_and_warns_below_five(synthetic):
    rows = {(r["x"], r["y"]): r
            for r in read_csv(synthetic["out"] / "tables" / "probability_of_improvement.csv")}
    assert set(rows) == {("sac_lle", "sac"), ("sac_lle", "concat"), ("sac_lle", "sac_recon")}
    envs = METHOD_ENVS["sac"]
    x, y = raw_matrix("sac_lle", envs), raw_matrix("sac", envs)
    row = rows[("sac_lle", "sac")]
    # Per env 21 of the 25 pairs: sac_lle's (47, 50, 51, 52, 62) x SCALE vs sac's
    # (25, 38, 40, 43, 54) x SCALE; the same in every env, and rank based.
    assert float(row["probability_of_improvement"]) == pytest.approx(float(improvement(x, y)))
    assert float(improvement(x, y)) == pytest.approx(0.84)
    assert_ci_close((float(row["ci_low"]), float(row["ci_high"])), improvement_ci(x, y))
    assert row["warning"] == ""
    small = rows[("sac_lle", "concat")]
    assert float(small["probability_of_improvement"]) == pytest.approx(float(
        improvement(raw_matrix("sac_lle", ("EnvA",)), raw_matrix("concat", ("EnvA",)))))
    assert small["warning"].startswith("n=2 < 5: CI not meaningful")
    page = (synthetic["out"] / "index.html").read_text()
    assert '<p class="warn">P(sac_lle &gt; concat)' in page


def test_per_env_normalised_iqm_and_mean_match_a_bootstrap_of_the_normalised_scores(synthetic):
    rows = {(r["env"], r["variant"]): r
            for r in read_csv(synthetic["out"] / "tables" / "final_scores_per_env.csv")}
    for env in ("EnvA", "EnvB"):  # different references: each env its own
        for method in ("sac_lle", "sac", "sac_recon"):
            row, column = rows[(env, method)], norm_matrix(method, (env,))
            assert float(row["normalized_iqm"]) == pytest.approx(trimmed_mean(column), rel=1e-9)
            assert float(row["normalized_mean"]) == pytest.approx(column.mean(), rel=1e-9)
            for name, stat in (("normalized_iqm", trimmed_mean),
                               ("normalized_mean", lambda m: m.mean(axis=(-2, -1)))):
                assert_ci_close((float(row[f"{name}_ci_low"]), float(row[f"{name}_ci_high"])),
                                bootstrap_ci(column, stat))
    assert all(rows[("EnvC", m)]["normalized_iqm"] == "" for m in ("sac_lle", "sac"))


def test_probability_of_improvement_per_env(synthetic):
    rows = {(r["env"], r["x"], r["y"]): r for r in
            read_csv(synthetic["out"] / "tables" / "probability_of_improvement_per_env.csv")}
    # concat shares one env with sac_lle: its across-env row is that env's, not repeated.
    assert set(rows) == ({(env, "sac_lle", "sac") for env in ("EnvA", "EnvB", "EnvC")}
                         | {(env, "sac_lle", "sac_recon") for env in ("EnvA", "EnvB")})
    for (env, x, y), row in rows.items():
        mx, my = raw_matrix(x, (env,)), raw_matrix(y, (env,))
        assert float(row["probability_of_improvement"]) == pytest.approx(float(improvement(mx, my)))
        assert_ci_close((float(row["ci_low"]), float(row["ci_high"])), improvement_ci(mx, my))
    # sac_lle's (47, 50, 51, 52, 62) vs sac_recon's (15.5, 27.5, 46.5, 50.5, 51.5) x SCALE:
    # 3 + 3 + 4 + 5 + 5 = 20 of 25 pairs.
    assert float(rows[("EnvB", "sac_lle", "sac_recon")]["probability_of_improvement"]) == (
        pytest.approx(0.8))


LEVEL_FRACTIONS = (0.5, 0.8)


def steps_to_level(method: str, env: str,
                   fraction: float) -> tuple[float, dict[int, tuple[int, bool]]]:
    """The level (normalised) and per seed (first evaluated step at or above it, censored),
    from the formulas of this file: the level is fraction x sac's final IQM."""
    level = fraction * trimmed_mean(norm_matrix("sac", (env,)))
    out = {}
    for seed in OFFSETS[method]:
        hits = [s for s in eval_steps(method, seed) if normalised(method, env, seed, s) >= level]
        out[seed] = (hits[0], False) if hits else (BUDGET, True)
    return level, out


def test_env_steps_to_a_fraction_of_sacs_final_level(synthetic):
    out = synthetic["out"] / "tables"
    rows = {(r["env"], float(r["fraction"]), r["variant"]): r
            for r in read_csv(out / "steps_to_level_per_env.csv")}
    assert {env for env, _, _ in rows} == {"EnvA", "EnvB"}  # EnvC: no references, no level
    assert {f for _, f, _ in rows} == set(LEVEL_FRACTIONS)  # the default fractions
    by_seed: dict[tuple[float, str], dict[tuple[str, int], tuple[int, bool]]] = {}
    for method, envs in METHOD_ENVS.items():
        for env in (e for e in envs if e in REFERENCES):
            lo, hi = REFERENCES[env]
            for fraction in LEVEL_FRACTIONS:
                level, runs = steps_to_level(method, env, fraction)
                row = rows[(env, fraction, method)]
                assert float(row["level_normalized"]) == pytest.approx(level, rel=1e-9)
                assert float(row["level_raw"]) == pytest.approx(lo + level * (hi - lo))
                censored = sum(c for _, c in runs.values())
                assert (int(row["reached"]), int(row["censored"])) == (len(runs) - censored,
                                                                       censored)
                steps = np.array([[runs[s][0]] for s in sorted(runs)], dtype=float)
                assert float(row["iqm_steps"]) == pytest.approx(trimmed_mean(steps))
                if len(runs) >= 5:
                    assert_ci_close((float(row["iqm_steps_ci_low"]),
                                     float(row["iqm_steps_ci_high"])),
                                    bootstrap_ci(steps, trimmed_mean))
                by_seed.setdefault((fraction, method), {}).update(
                    {(env, s): v for s, v in runs.items()})
    # sac's seed 0 on EnvA ends at 25 < 0.8 x its IQM (raw level 30.3): censored, and one
    # of five is in the trimmed quarter, so the IQM is exact.
    censored = rows[("EnvA", 0.8, "sac")]
    assert censored["censored"] == "1" and "IQM exact" in censored["censoring"]
    # sac_recon's seeds 0 and 1 end below it: 2 of 5, more than the trimmed quarter.
    assert rows[("EnvA", 0.8, "sac_recon")]["censored"] == "2"
    assert "lower bound" in rows[("EnvA", 0.8, "sac_recon")]["censoring"]
    across = {(float(r["fraction"]), r["variant"]): r for r in read_csv(out / "steps_to_level.csv")}
    for (fraction, method), runs in by_seed.items():
        envs = sorted({env for env, _ in runs})
        seeds = sorted(OFFSETS[method])
        matrix = np.array([[runs[(env, s)][0] / BUDGET for env in envs] for s in seeds])
        row = across[(fraction, method)]
        assert row["env_names"] == " ".join(envs) and int(row["runs_per_env"]) == len(seeds)
        assert int(row["censored"]) == sum(runs[(env, s)][1] for env in envs for s in seeds)
        assert float(row["iqm_budget_fraction"]) == pytest.approx(trimmed_mean(matrix))
        if len(seeds) >= 5:
            assert_ci_close((float(row["iqm_budget_fraction_ci_low"]),
                             float(row["iqm_budget_fraction_ci_high"])),
                            bootstrap_ci(matrix, trimmed_mean))
    assert len(read_csv(out / "steps_to_level_runs.csv")) == len(LEVEL_FRACTIONS) * sum(
        len(OFFSETS[m]) * len([e for e in envs if e in REFERENCES])
        for m, envs in METHOD_ENVS.items())
    assert_figure(synthetic["out"] / "figures" / "steps_to_level.png")


def test_power_gives_the_smallest_difference_the_design_detects(synthetic):
    import scipy.stats

    rows = {(r["scope"], r["x"], r["y"]): r
            for r in read_csv(synthetic["out"] / "tables" / "power.csv")}
    aggregate = {r["variant"]: r for r in read_csv(synthetic["out"] / "tables" / "aggregates.csv")}
    z = scipy.stats.norm.ppf(0.975)
    for y in ("sac", "sac_recon"):
        x, yy = norm_matrix("sac_lle", ("EnvA", "EnvB")), norm_matrix(y, ("EnvA", "EnvB"))
        row = rows[("across envs", "sac_lle", y)]
        assert row["scale"] == "normalised" and row["env_names"] == "EnvA EnvB"
        # The difference of the across-env means: Welch-Satterthwaite, written here.
        parts = [np.var(m[:, j], ddof=1) / 5 / 4 for m in (x, yy) for j in range(2)]
        se = math.sqrt(sum(parts))
        df = sum(parts) ** 2 / sum(p ** 2 / 4 for p in parts)
        assert float(row["df_mean"]) == pytest.approx(df, rel=1e-9)
        nc, t = float(row["mdd_mean"]) / se, scipy.stats.t.ppf(0.975, df)
        power = scipy.stats.nct.sf(t, df, nc) + scipy.stats.nct.cdf(-t, df, nc)
        assert power == pytest.approx(0.8, abs=1e-5)
        assert float(row["observed_mean_difference"]) == pytest.approx(x.mean() - yy.mean())
        # IQM: the standard errors read off the aggregates' CIs, a z-test.
        se_iqm = math.hypot(*((float(aggregate[v]["iqm_ci_high"])
                               - float(aggregate[v]["iqm_ci_low"])) / (2 * z)
                              for v in ("sac_lle", y)))
        assert float(row["mdd_iqm"]) == pytest.approx(
            (z + scipy.stats.norm.ppf(0.8)) * se_iqm, rel=1e-4)
        assert float(row["observed_iqm_difference"]) == pytest.approx(
            trimmed_mean(x) - trimmed_mean(yy))
        assert float(row["sd_x"]) == pytest.approx(
            math.sqrt(np.mean([np.var(x[:, j], ddof=1) for j in range(2)])))
    # Per env: EnvC has no references, so its row is on raw scores; Welch's test of scipy.
    row = rows[("EnvC", "sac_lle", "sac")]
    assert row["scale"] == "raw"
    x, yy = raw_matrix("sac_lle", ("EnvC",))[:, 0], raw_matrix("sac", ("EnvC",))[:, 0]
    welch = scipy.stats.ttest_ind(x, yy, equal_var=False)
    assert float(row["df_mean"]) == pytest.approx(welch.df, rel=1e-9)
    se = (x.mean() - yy.mean()) / welch.statistic
    nc, t = float(row["mdd_mean"]) / se, scipy.stats.t.ppf(0.975, welch.df)
    assert (scipy.stats.nct.sf(t, welch.df, nc)
            + scipy.stats.nct.cdf(-t, welch.df, nc)) == pytest.approx(0.8, abs=1e-5)
    assert rows[("EnvA", "sac_lle", "concat")]["small_n"] == "n=2 < 5: CI not meaningful"
    assert ("across envs", "sac_lle", "concat") not in rows  # concat ran on EnvA only


def test_failed_and_running_runs_are_listed_and_not_averaged(synthetic):
    rows = {r["run_id"]: r for r in read_csv(synthetic["out"] / "tables" / "runs.csv")}
    assert rows[synthetic["failed"]]["included"] == "no"
    assert rows[synthetic["failed"]]["reason"] == "status FAILED"
    assert rows[synthetic["running"]]["included"] == "no"
    assert rows[synthetic["running"]]["reason"] == "status RUNNING"
    assert sum(r["included"] == "yes" for r in rows.values()) == INCLUDED
    page = (synthetic["out"] / "index.html").read_text()
    assert synthetic["failed"] in page and synthetic["running"] in page
    curves = read_csv(synthetic["out"] / "tables" / "curves.csv")
    assert max(float(r["mean"]) for r in curves if r["mean"]) < 1000  # no 1e6 averaged in


def test_the_page_prints_the_provenance_of_the_aggregated_runs(synthetic):
    rows = read_csv(synthetic["out"] / "tables" / "provenance.csv")
    assert len(rows) == 1
    assert rows[0]["commit"] == COMMIT and int(rows[0]["runs"]) == INCLUDED
    assert rows[0]["torch"] == VERSIONS["torch"] and rows[0]["mujoco"] == VERSIONS["mujoco"]
    page = (synthetic["out"] / "index.html").read_text()
    assert COMMIT in page and "MIXED PROVENANCE" not in page


def test_the_page_opens_with_the_answer(synthetic):
    """The summary comes first (right under the title), before every detail section: per env
    every variant's IQM and mean with their CIs, the normalised aggregates across envs, the
    probabilities of improvement, the small-n warning and the main figures; then links to
    the details, the provenance and run lists among the last."""
    out = synthetic["out"]
    page = (out / "index.html").read_text()
    anchors = re.findall(r'<h2 id="([^"]+)">', page)
    assert anchors[0] == "summary"
    assert anchors.index("learning_curves") < anchors.index("provenance")
    assert {"runs", "references_normalisation", "definitions"} <= set(anchors)
    start = page.index('<h2 id="summary">')
    summary = page[start:page.index("<h2", start + 1)]
    assert page.index("<h1>") < start and page[:start].count("<table>") == 0

    def cells(*values: str) -> str:
        return "".join(f"<td>{html.escape(v)}</td>" for v in values)

    def ci(row: dict[str, str], name: str) -> str:
        return " ".join((f"{float(row[name]):.4g}", f"[{float(row[name + '_ci_low']):.4g},",
                         f"{float(row[name + '_ci_high']):.4g}]"))

    def ci_or_dash(row: dict[str, str], name: str) -> str:
        return ci(row, name) if row[name] else "-"  # EnvC: no references

    per_env = read_csv(out / "tables" / "final_scores_per_env.csv")
    assert len(per_env) == sum(len(envs) for envs in METHOD_ENVS.values())
    for row in per_env:  # the numbers the tests above check against independent ones
        assert cells(row["env"], row["variant"], row["n"], f"{BUDGET:,}", ci(row, "iqm"),
                     ci(row, "mean"), ci_or_dash(row, "normalized_iqm"),
                     ci_or_dash(row, "normalized_mean")) in summary, row
    assert cells("EnvA", "sac_lle", "5", "10,000") + "<td>51 [" in summary  # IQM 51
    assert '<tr class="small-n">' + cells("EnvA", "concat", "2") in summary
    for row in read_csv(out / "tables" / "aggregates.csv"):
        assert cells(row["variant"], row["env_names"], row["runs_per_env"], ci(row, "iqm"),
                     ci(row, "mean"), ci(row, "optimality_gap")) in summary, row
    for row in read_csv(out / "tables" / "probability_of_improvement.csv"):
        p = " ".join((f"{float(row['probability_of_improvement']):.4g}",
                      f"[{float(row['ci_low']):.4g},", f"{float(row['ci_high']):.4g}]"))
        assert cells(f"P({row['x']} > {row['y']})", row["envs"],
                     f"{row['runs_x']} vs {row['runs_y']}", p, row["warning"]) in summary
    assert "<td>0.84 [" in summary  # P(sac_lle > sac), the pair count above
    for row in read_csv(out / "tables" / "steps_to_level.csv"):
        steps = " ".join((f"{float(row['iqm_budget_fraction']):.4g}",
                          f"[{float(row['iqm_budget_fraction_ci_low']):.4g},",
                          f"{float(row['iqm_budget_fraction_ci_high']):.4g}]"))
        total = int(row["reached"]) + int(row["censored"])
        assert cells(f"{float(row['fraction']):g} x sac final IQM", row["variant"],
                     row["env_names"], row["runs_per_env"], f"{row['reached']} of {total}",
                     steps, row["censoring"]) in summary, row
    for row in read_csv(out / "tables" / "power.csv"):
        sentence = html.escape(sections.power_sentence(row))
        assert (sentence in summary) == (row["scope"] == "across envs"), row
    assert ('<p class="warn">Fewer than 5 runs: concat across envs, concat on EnvA.'
            in summary)
    figures = re.findall(r'<img src="([^"]+)"', summary)
    assert figures == [f"figures/curves_{env}_eval_episode_return_mean.png"
                       for env in ("EnvA", "EnvB", "EnvC")] + [
        "figures/probability_of_improvement.png", "figures/aggregates.png",
        "figures/steps_to_level.png"]
    contents = re.search(r'<nav class="contents">(.*?)</nav>', page).group(1)
    assert re.findall(r'href="#([^"]+)"', contents) == anchors[1:]


def test_every_figure_is_a_150_dpi_png_with_an_svg(synthetic):
    out = synthetic["out"]
    expected = [
        "curves_EnvA_eval_episode_return_mean.png", "curves_EnvC_eval_episode_return_mean.png",
        "curves_EnvA_eval_success_rate.png", "curves_EnvA_train_episode_return_mean.png",
        "ablations_EnvA.png", "aggregates.png", "performance_profiles.png",
        "probability_of_improvement.png", "steps_to_level.png",
    ]
    pngs = sorted((out / "figures").glob("*.png"))
    assert {p.name for p in pngs} >= set(expected)
    for png in pngs:
        assert_figure(png)
    assert not (out / "figures" / "ablations_EnvB.png").exists()  # no ablated method there
    assert not (out / "figures" / "curves_EnvB_eval_success_rate.png").exists()
    curve_svg = (out / "figures" / "curves_EnvA_eval_episode_return_mean.svg").read_text()
    assert "environment steps" in curve_svg and "evaluation return" in curve_svg
    assert "concat (n=2 &lt; 5: no CI)" in curve_svg
    page = (out / "index.html").read_text()
    sources = re.findall(r'<img src="([^"]+)"', page)
    assert {f"figures/{name}" for name in expected} <= set(sources)
    for src in sources:
        assert not src.startswith(("/", "http")) and (out / src).is_file(), src
        assert f'<a href="{src[:-4]}.svg"><img src="{src}"' in page


def test_report_is_logged_as_a_report_run_in_its_own_experiment(synthetic):
    """Report runs do not mix with the trials; they go to <name>-reports."""
    client = synthetic["client"]
    report_filter = "tags.`lle_service.report` = '1'"
    assert client.search_runs([synthetic["experiment_id"]], filter_string=report_filter) == []
    reports = client.get_experiment_by_name(f"{EXPERIMENT}-reports")
    assert reports is not None and EXPERIMENT in reports.tags["mlflow.note.content"]
    runs = client.search_runs([reports.experiment_id], filter_string=report_filter)
    assert len(runs) == 1 and runs[0].info.status == "FINISHED"
    run_id = runs[0].info.run_id
    logged = {a.path for a in client.list_artifacts(run_id, "report")}
    assert {"report/index.html", "report/figures", "report/tables"} <= logged
    # MLflow's UI opens it on its runs table (the link `report` prints; see
    # tests/test_training.py), whose column tells report runs apart: what each was made of.
    assert reports.tags["mlflow.experimentKind"] == "custom_model_development"
    view = json.loads(reports.tags["mlflow.sharedViewState.lle-service"])
    assert json.loads(view["state"])["selectedColumns"] == ["tags.`lle_service.report.source`"]
    assert runs[0].data.tags["lle_service.report.source"] == f"experiment '{EXPERIMENT}'"


def test_compute_table_has_the_medians_and_the_hardware(synthetic):
    rows = read_csv(synthetic["out"] / "tables" / "compute.csv")
    by_key = {(r["env"], r["method"], r["gpu"]): r for r in rows}
    # (EnvA, EnvB, EnvC) x (sac_lle, sac) + concat on EnvA + sac_recon on EnvA, EnvB, + GPU run
    assert len(rows) == 10

    def run_medians(seed: int) -> tuple[float, float]:
        training = [throughput(seed, i) for i in range(1, len(train_steps(seed)))]
        return (statistics.median(t[0] for t in training),
                statistics.median(t[1] for t in training))

    for (env, method, gpu), row in by_key.items():
        seeds = [s for s in OFFSETS[method] if (gpu != "none") == ((env, method, s) == GPU_RUN)]
        assert int(row["runs"]) == len(seeds)
        assert float(row["env_steps_per_s_median"]) == pytest.approx(
            statistics.median(run_medians(s)[0] for s in seeds))
        assert float(row["updates_per_s_median"]) == pytest.approx(
            statistics.median(run_medians(s)[1] for s in seeds))
    assert ("EnvA", "sac", "NVIDIA H100 80GB HBM3") in by_key


# ---- refusals and small n ---------------------------------------------------------------


def test_min_max_self_normalisation_is_refused_in_one_line(synthetic, tmp_path, capsys):
    out = tmp_path / "minmax"
    code = main(["report", "--experiment", EXPERIMENT, "--tracking-uri", synthetic["uri"],
                 "--out", str(out), "--normalize", "minmax", "--no-checkpoints", "--no-log"])
    err = capsys.readouterr().err.strip().splitlines()
    assert code == 2 and len(err) == 1
    assert "--normalize minmax" in err[0] and "allowed: reference, none" in err[0]
    assert not out.exists()
    from lle_service.report import stats

    assert "minmax" not in stats.NORMALIZATIONS
    with pytest.raises(ValueError, match="min-max over the compared runs is not offered"):
        stats.check_normalization("minmax")


def test_two_seeds_and_mixed_code_are_refused_or_flagged(mlflow_server, tmp_path, capsys):
    """The issue's quick-start case: 2 seeds per method, P(improvement) 0.5 with CI [0, 1];
    and runs from two commits with two torch versions."""
    client = MlflowClient(tracking_uri=mlflow_server)
    exp_id = client.create_experiment("report-two-seeds")
    finals = {"sac_lle": (1.0, 4.0), "sac": (2.0, 3.0)}  # P = (0 + 0 + 1 + 1) / 4
    for method, values in finals.items():
        for seed, final in enumerate(values):
            code_tags = provenance() if seed == 0 else provenance("2" * 40, torch="2.12.0")
            log_run(client, exp_id, env="EnvA", method=method, seed=seed, tags=code_tags,
                    points={"eval/episode_return_mean": [(1000, 0.0), (2000, final)]})
    table = reference_table(tmp_path / "references.json", REFERENCES)
    args = ["report", "--experiment", "report-two-seeds", "--tracking-uri", mlflow_server,
            "--references", str(table), "--bootstrap-reps", "500", "--no-checkpoints",
            "--no-log"]
    assert main([*args, "--out", str(tmp_path / "refused")]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "2 commits" in err[0] and "torch: 2.12.0 | 2.13.0+cpu" in err[0]
    assert "--allow-mixed-provenance" in err[0] and not (tmp_path / "refused").exists()

    out = tmp_path / "flagged"
    assert main([*args, "--out", str(out), "--allow-mixed-provenance"]) == 0
    page = (out / "index.html").read_text()
    assert '<p class="warn">MIXED PROVENANCE' in page
    assert len(read_csv(out / "tables" / "provenance.csv")) == 2
    (p,) = read_csv(out / "tables" / "probability_of_improvement.csv")
    assert float(p["probability_of_improvement"]) == 0.5
    assert (float(p["ci_low"]), float(p["ci_high"])) == (0.0, 1.0)
    assert p["warning"] == "n=2 < 5: CI not meaningful; CI covers [0, 1]: no information"
    assert "CI covers [0, 1]: no information" in page
    assert "fewer than 5 runs for sac, sac_lle: no error band" in page
    for row in read_csv(out / "tables" / "aggregates.csv"):
        assert row["small_n"] == "n=2 < 5: CI not meaningful"


def test_sensitivity_of_a_sweep_has_the_per_value_means(mlflow_server, tmp_path):
    client = MlflowClient(tracking_uri=mlflow_server)
    exp_id = client.create_experiment("report-sensitivity")
    windows, eps_values, seeds = (3, 5, 7), ("1e-10", "1e-06"), (0, 1)

    def final(window: int, eps: str, seed: int, step: int) -> float:
        return step / 100 * (1 + window / 10) + math.log10(float(eps)) + seed

    for window in windows:
        for eps in eps_values:
            for seed in seeds:
                points = {"eval/episode_return_mean":
                          [(s, final(window, eps, seed, s)) for s in range(1000, 5001, 1000)]}
                log_run(client, exp_id, env="EnvS", method="sac_lle", seed=seed, points=points,
                        params={"lle.window": str(window), "lle.eps_z": eps},
                        tags={"sweep_id": "sens-0001"})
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
        assert int(row["runs"]) == 4 and row["small_n"] == "n=4 < 5: CI not meaningful"
        assert float(row["mean"]) == pytest.approx(statistics.mean(values))
        assert float(row["se"]) == pytest.approx(statistics.stdev(values) / 2)
    eps_rows = [r for r in rows if r["param"] == "lle.eps_z"]
    assert [r["value"] for r in eps_rows] == ["1e-10", "1e-06"]  # numeric order
    assert_figure(out / "figures" / "sensitivity_EnvS.png")
    finals = read_csv(out / "tables" / "final_scores.csv")
    assert len(finals) == 12  # the sweep's runs only
    assert "sac_lle [lle.eps_z=1e-10, lle.window=3]" in {r["variant"] for r in finals}
    page = (out / "index.html").read_text()
    assert "Not normalised, aggregated only within the env (raw scores): EnvS." in page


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

    for method in ("sac", "sac_lle", "sac_recon"):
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
    histogram = figures / "local_reconstruction_error_Pendulum-v1.png"
    assert_figure(histogram)
    svg = histogram.with_suffix(".svg").read_text()
    assert "log scale" in svg and "clipped tail" in svg
    # every measured method is in the histogram (a legend entry each), sac_recon too
    assert all(f"{method}: 1 run(s), 200 states" in svg
               for method in ("sac", "sac_lle", "sac_recon"))
    for stage in ("early", "middle", "late", "stages"):
        assert (figures / "attention_Pendulum-v1" / f"attention_{stage}.png").stat().st_size > 10_000
    errors = read_csv(out / "tables" / "local_reconstruction_error.csv")
    per_method = {m: [float(r["error"]) for r in errors if r["method"] == m]
                  for m in ("sac", "sac_lle", "sac_recon")}
    assert all(len(v) == 200 for v in per_method.values())  # one 200-step Pendulum episode
    assert all(math.isfinite(e) and e >= 0 for v in per_method.values() for e in v)
    # The controls, on the same states: each run's trained median is the histogram's.
    controls = {r["method"]: r
                for r in read_csv(out / "tables" / "reconstruction_controls_runs.csv")}
    assert set(controls) == {"sac", "sac_lle", "sac_recon"}
    for method, row in controls.items():
        assert (int(row["states"]), int(row["d"]), int(row["k"])) == (200, 8, 8)
        values = {name: float(row[name]) for name in ("trained", "untrained", "shuffled")}
        assert all(math.isfinite(v) and v >= 0 for v in values.values()), row
        assert values["shuffled"] != values["trained"]
        assert values["trained"] == pytest.approx(statistics.median(per_method[method]),
                                                  rel=1e-6)
    summary = {r["method"]: r for r in read_csv(out / "tables" / "reconstruction_controls.csv")}
    assert float(summary["sac_recon"]["untrained_median"]) == pytest.approx(
        float(controls["sac_recon"]["untrained"]))
    # Real runs: provenance from this checkout, Pendulum normalised by the shipped table.
    page = (out / "index.html").read_text()
    references = {r["env"]: r for r in read_csv(out / "tables" / "references.csv")}
    assert float(references["Pendulum-v1"]["upper_reference"]) == 0.0
    assert float(references["Pendulum-v1"]["random_return"]) < -900
    assert "provenance.csv" in page
    assert "Local reconstruction error: untrained and shuffled controls" in page
    client = MlflowClient(tracking_uri=mlflow_server)
    exp_id = client.get_experiment_by_name("report-checkpoints-reports").experiment_id
    report_run = client.search_runs([exp_id], "tags.`lle_service.report` = '1'")[0]
    logged = {a.path for a in client.list_artifacts(report_run.info.run_id, "report/figures")}
    assert "report/figures/local_reconstruction_error_Pendulum-v1.png" in logged


def _local_reconstruction_error_reference(obs: np.ndarray, z: np.ndarray, k: int,
                                           reg: float = 1e-3) -> np.ndarray:
    """rllib_models.lle.local_reconstruction_error(normalize=True), written again in numpy:
    the k nearest other states in observation space, sum-to-one least-squares weights
    reconstructing z_i from their z's (Gram + reg * trace * I), the mean squared residual
    over the d dims, divided by the embeddings' mean per-dim variance."""
    obs, z = obs.astype(np.float64), z.astype(np.float64)
    d2 = ((obs[:, None, :] - obs[None, :, :]) ** 2).sum(-1)
    np.fill_diagonal(d2, np.inf)
    errors = np.empty(len(obs))
    for i, row in enumerate(d2):
        z_nb = z[np.argsort(row)[:k]]
        gram = (z_nb - z[i]) @ (z_nb - z[i]).T
        gram += (reg + 1e-10) * np.trace(gram) * np.eye(k)
        w = np.linalg.solve(gram, np.ones(k))
        w /= w.sum()
        errors[i] = np.mean((z[i] - w @ z_nb) ** 2)
    return errors / z.var(axis=0).mean()


@pytest.mark.parametrize("method", ["sac", "sac_lle"])
def test_the_untrained_control_is_a_fresh_module_seeded_by_the_run(tmp_path, method):
    """analyse_controls on a saved module whose weights are not the initialisation under
    the run's seed: "untrained" is the same architecture initialised under that seed (built
    here), "trained" the checkpoint's, "shuffled" the trained rows permuted by the seed; each
    median against the numpy reference of the error; building the untrained module does
    not move the caller's torch RNG."""
    from types import SimpleNamespace

    import torch
    from ray.rllib.core import DEFAULT_MODULE_ID

    from lle_service.checkpoints import build_module, load_checkpoint, write_checkpoint_files
    from lle_service.config import Experiment
    from lle_service.report.checkpoints import ROLLOUT_SEED
    from lle_service.report.reconstruction_controls import analyse_controls, control_embedding
    from lle_service.rollout import rollout

    run_seed = 3
    experiment = Experiment.model_validate({
        "env": "Pendulum-v1", "method": method, "seed": run_seed,
        "protocol": {"preset": "default", "horizon": 60, "learning_starts": 100,
                     "batch_size": 16, "lle_batch_size": 32},
        "sac": {"feature_dim": 4, "encoder_hidden": [16], "actor_hidden": [16],
                "critic_hidden": [16]},
        "lle": {"token_size": 2}, "stop": {"env_steps": 200},
        "tracking": {"enabled": False}})
    torch.manual_seed(run_seed + 100)  # the "trained" weights: not the run seed's init
    weights = {name: value.detach().numpy().copy()
               for name, value in build_module(experiment).state_dict().items()}
    algo = SimpleNamespace(learner_group=SimpleNamespace(
        get_weights=lambda module_ids: {DEFAULT_MODULE_ID: weights}))
    write_checkpoint_files(tmp_path, algo, experiment, run_id=None, tracking_uri=None)

    # The states analyse_controls measures on (the checkpoint section's rollout), and the
    # caller's torch RNG after loading and rolling out: building the untrained module under
    # the run's seed must not move it further.
    torch.manual_seed(12345)
    trained, _, _ = load_checkpoint(tmp_path)
    obs = torch.as_tensor(np.concatenate(
        rollout(trained, experiment, 1, seed=ROLLOUT_SEED).observations), dtype=torch.float32)
    rng_after_rollout = torch.get_rng_state()
    torch.manual_seed(12345)
    result = analyse_controls(tmp_path, method, episodes=1, seed=run_seed)
    assert torch.equal(torch.get_rng_state(), rng_after_rollout)

    torch.manual_seed(run_seed)
    untrained = build_module(experiment).eval()
    z = {"trained": control_embedding(trained, method, obs).numpy(),
         "untrained": control_embedding(untrained, method, obs).numpy()}
    z["shuffled"] = z["trained"][torch.randperm(
        len(obs), generator=torch.Generator().manual_seed(run_seed)).numpy()]
    assert (result.states, result.d, result.k) == (60, 4, 4)
    expected = {name: float(np.median(_local_reconstruction_error_reference(
        obs.numpy(), z[name], k=4))) for name in ("trained", "untrained", "shuffled")}
    # The premise: the two modules' errors are far apart, so a mix-up shows.
    assert abs(expected["untrained"] - expected["trained"]) > 0.05 * expected["trained"]
    assert result.medians == pytest.approx(expected, rel=1e-4)


def test_a_run_with_fewer_updates_than_its_protocol_makes_is_flagged_not_averaged():
    """A restored run that counted its buffer refill as env steps (what the service did
    before): 3,000 updates at 5,000 env steps where the UTD-1 protocol after 1,000 warm-up
    steps makes 4,000. It is left out with the count; its uninterrupted twin is kept; a
    protocol of 2,500 steps then 1,000 updates is counted by its cycles."""
    from lle_service.report.data import RunRecord, exclusion_reason, expected_updates

    params = {"protocol.learning_starts": "1000", "protocol.train_every": "1",
              "protocol.gradient_steps": "1", "sac.num_env_runners": "0",
              "sac.num_envs_per_env_runner": "1"}
    tags = {"env": "Pendulum-v1", "method": "sac", "seed": "0", "tune.num_restores": "1"}

    def record(updates: float) -> RunRecord:
        return RunRecord("r", "n", "FINISHED", "1", tags, params,
                         {"eval/episode_return_mean": -150.0, "env_steps": 5000.0,
                          "updates": updates})

    assert exclusion_reason(record(4000.0), "eval/episode_return_mean") is None
    reason = exclusion_reason(record(3000.0), "eval/episode_return_mean")
    assert reason == ("3,000 SAC updates at 5,000 env steps where its protocol makes 4,000 "
                      "(-1,000; restored 1 time(s))")
    robosuite = {**params, "protocol.learning_starts": "3300", "protocol.train_every": "2500",
                 "protocol.gradient_steps": "1000"}
    assert expected_updates(robosuite, 3300 + 2 * 2500) == 2000
    assert expected_updates(robosuite, 3300 + 2 * 2500 - 1) == 1000
    assert expected_updates({**params, "sac.num_envs_per_env_runner": "4"}, 5000) is None
