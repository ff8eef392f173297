"""Sweeps beyond grids: a `search` block (distributions over dotted paths, sampled
`num_samples` times and crossed with the grid), Optuna's TPE, early stopping with ASHA, and
the report's tuning and sensitivity sections.

The draws are checked against Tune's own generator (same file, same values; every
configuration at every grid point) and, 3,000 of them, against scipy.stats; a real ASHA
sweep on Pendulum stops trials and its report lists them apart; a real Optuna sweep is
interrupted with SIGINT and resumed without a configuration drawn twice or lost; fANOVA
ranks a synthetic objective's one relevant hyperparameter first, directly and from MLflow
runs through `lle-service report`. Bad search blocks are in tests/test_bad_inputs.py's
corpus (one line each)."""

from __future__ import annotations

import csv
import json
import math
import signal
import time
from pathlib import Path

import numpy as np
import pytest
import yaml
from mlflow.entities import Metric, Param
from mlflow.tracking import MlflowClient

from conftest import tiny_sweep_base
from lle_service.cli import main
from lle_service.config import ConfigError, Sweep, load_config

REPO = Path(__file__).resolve().parents[1]
CONFIGS = REPO / "tune_configs"

#: A trial of a few hundred Pendulum steps with tiny nets, evaluated every 200 env steps
#: (ASHA's rung and the searchers read the evaluation return).
TINY_BASE = tiny_sweep_base(learning_starts=100, eval_every=200, log_every=100)


def sampled_sweep(**changes) -> dict:
    data = {"name": "sampled", "base": TINY_BASE,
            "grid": {"method": ["sac", "sac_lle"], "seed": [0, 1]},
            "search": {"num_samples": 3, "seed": 7, "space": {
                "sac.tau": {"loguniform": [0.001, 0.05]},
                "lle.window": {"choice": [3, 5, 7]},
                "protocol.batch_size": {"qrandint": [16, 64, 16]}}}}
    data.update(changes)
    return data


def read_csv(path: Path) -> list[dict[str, str]]:
    with path.open() as handle:
        return list(csv.DictReader(handle))


# --------------------------------------------------------------------------------------
# The search block and its draws
# --------------------------------------------------------------------------------------


def test_the_yaml_spelling_counts_grid_points_times_samples(tmp_path, capsys):
    path = tmp_path / "sampled.yaml"
    path.write_text(yaml.safe_dump(sampled_sweep()))
    sweep = load_config(path)
    assert isinstance(sweep, Sweep)
    assert len(sweep.grid_points()) == 4 and sweep.num_trials == 4 * 3
    dist = sweep.search.space["sac.tau"]
    assert (dist.kind, dist.low, dist.high, dist.is_log) == ("loguniform", 0.001, 0.05, True)
    assert sweep.search.space["protocol.batch_size"].spec() == {"qrandint": [16, 64, 16]}
    assert main(["validate", str(path)]) == 0
    assert capsys.readouterr().out.strip() == (
        f"OK {path}: sweep 'sampled' with 12 trial(s) (4 grid point(s) x 3 random sample(s))")
    # Counted against max_trials before anything is expanded or drawn: one line.
    with pytest.raises(ConfigError) as err:
        Sweep.model_validate(sampled_sweep(max_trials=11)).grid_points()
    assert err.value.errors == [
        "<sweep>: search: 12 trials (method 2 x seed 2 x search.num_samples 3) exceed "
        "max_trials (11); shrink the grid or num_samples or raise max_trials"]


def tune_generated_configs(sweep: Sweep, storage: Path) -> list[dict]:
    """The trial configs Tune's BasicVariantGenerator makes for the sweep, in order (what
    the driver hands the Tuner; no Ray needed to generate them). ``storage``: the Tune
    experiment's storage path, a test's own tmp_path (never a folder shared by runs)."""
    from ray.tune.experiment import Experiment as TuneExperiment

    from lle_service.config import sweep_axes
    from lle_service.orchestration.sweep.search import tune_search

    setup = tune_search(sweep, sweep_axes(sweep))
    generator = setup.search_alg
    generator.add_configurations(TuneExperiment(
        "draws", lambda config: None, config=setup.param_space,
        num_samples=setup.num_samples, storage_path=str(storage / "tune-draws")))
    configs = []
    while (trial := generator.next_trial()) is not None:
        configs.append(trial.config)
    return configs


def test_random_draws_are_seeded_and_shared_by_every_grid_point(tmp_path):
    from lle_service.orchestration.sweep.search import random_configs

    path = tmp_path / "s.yaml"
    path.write_text(yaml.safe_dump(sampled_sweep()))
    first, again = load_config(path), load_config(path)
    draws = random_configs(first)
    assert draws == random_configs(again)  # same file -> same configurations
    other = Sweep.model_validate(sampled_sweep(search={**sampled_sweep()["search"], "seed": 8}))
    assert random_configs(other) != draws
    assert len({json.dumps(d, sort_keys=True) for d in draws}) == 3
    for d in draws:
        assert 0.001 <= d["sac.tau"] <= 0.05 and d["lle.window"] in (3, 5, 7)
        assert d["protocol.batch_size"] in (16, 32, 48, 64)
    # What Tune generates: every configuration at every grid point (envs x methods x seeds
    # x samples), in sample order, with exactly these values.
    from lle_service.config import sweep_axes
    from lle_service.orchestration.sweep.search import tune_search

    limited = Sweep.model_validate(sampled_sweep(max_concurrent_trials=2))
    assert tune_search(limited, sweep_axes(limited)).search_alg.max_concurrent == 2
    configs = tune_generated_configs(first, tmp_path)
    assert len(configs) == 12
    for i, draw in enumerate(draws):
        block = configs[4 * i: 4 * i + 4]
        assert {(c["method"], c["seed"]) for c in block} == {
            ("sac", 0), ("sac", 1), ("sac_lle", 0), ("sac_lle", 1)}
        assert all({k: c[k] for k in draw} == draw for c in block)


def test_random_draws_follow_their_distributions_with_both_bounds_drawn():
    """3,000 draws of the random searcher (random_configs, what the sweep runs) against
    scipy.stats, not against Tune: Kolmogorov-Smirnov for uniform and loguniform, chi-square
    against the pmf for the discrete kinds, whose draws are exactly their documented values
    with both bounds drawn (randint's and qrandint's upper bounds are inclusive in the file,
    also for q = 1, where Tune's own qrandint excludes it)."""
    from scipy import stats

    from lle_service.orchestration.sweep.search import random_configs

    n = 3000
    space = {"lle.lr_z": {"uniform": [1e-4, 1e-2]},
             "sac.tau": {"loguniform": [1e-3, 5e-2]},
             "lle.lambda_rec": {"quniform": [0.0, 1.0, 0.25]},
             "lle.window": {"randint": [3, 7]},
             "protocol.batch_size": {"qrandint": [16, 64, 16]},
             "lle.n_max_z": {"qrandint": [1, 4, 1]}}
    sweep = Sweep.model_validate({"name": "dists", "base": TINY_BASE, "max_trials": n,
                                  "search": {"num_samples": n, "seed": 11, "space": space}})
    assert len(sweep.grid_points()) == 1 and sweep.num_trials == n  # a valid space
    draws = random_configs(sweep)
    values = {path: np.array([d[path] for d in draws]) for path in space}

    ks = {"lle.lr_z": stats.uniform(loc=1e-4, scale=1e-2 - 1e-4),
          "sac.tau": stats.loguniform(1e-3, 5e-2)}
    for path, reference in ks.items():
        assert stats.kstest(values[path], reference.cdf).pvalue > 1e-3, path
    # The test can tell them apart: the loguniform draws are not uniform on their range.
    assert stats.kstest(values["sac.tau"], stats.uniform(loc=1e-3, scale=5e-2 - 1e-3).cdf
                        ).pvalue < 1e-9

    # quniform: U(low, high) rounded to the nearest multiple of q (the end values get the
    # half-cells inside the range); the integer kinds: uniform over their allowed values.
    support = np.arange(0.0, 1.0 + 1e-9, 0.25)
    cell = stats.uniform(loc=0.0, scale=1.0)
    discrete = {
        "lle.lambda_rec": (support, cell.cdf(support + 0.125) - cell.cdf(support - 0.125)),
        "lle.window": (np.arange(3, 8), stats.randint(3, 8).pmf(np.arange(3, 8))),
        "protocol.batch_size": (np.array([16, 32, 48, 64]), stats.randint(1, 5).pmf([1, 2, 3, 4])),
        "lle.n_max_z": (np.arange(1, 5), stats.randint(1, 5).pmf(np.arange(1, 5))),
    }
    for path, (allowed, pmf) in discrete.items():
        counts = np.array([np.isclose(values[path], v, rtol=0, atol=1e-12).sum()
                           for v in allowed])
        assert counts.sum() == n, (path, sorted(set(values[path].tolist())))  # nothing else
        assert counts[0] > 0 and counts[-1] > 0, (path, counts)  # both bounds drawn
        assert math.isclose(pmf.sum(), 1.0)
        assert stats.chisquare(counts, f_exp=pmf * n).pvalue > 1e-3, (path, counts)
    for path in ("lle.window", "protocol.batch_size", "lle.n_max_z"):
        assert all(type(d[path]) is int for d in draws), path


def test_the_shipped_tuning_sweeps(tmp_path):
    """tune_sac_lift.yaml is fair: both methods run the same configurations (same space,
    same count, same seeds, same budget and scheduler); sensitivity_sampled.yaml samples the
    LLE settings of SAC-LLE alone."""
    tuning = load_config(CONFIGS / "tune_sac_lift.yaml", check_resources=False)
    configs = tune_generated_configs(tuning, tmp_path)
    paths = list(tuning.search.space)
    by_method = {m: sorted(json.dumps({p: c[p] for p in paths + ["seed"]}, sort_keys=True)
                           for c in configs if c["method"] == m) for m in ("sac", "sac_lle")}
    assert len(by_method["sac"]) == 48 and by_method["sac"] == by_method["sac_lle"]
    assert {e.stop.env_steps for e in tuning.expand()} == {200_000}
    assert tuning.scheduler.type == "asha" and not any(p.startswith("lle.") for p in paths)
    sensitivity = load_config(CONFIGS / "sensitivity_sampled.yaml", check_resources=False)
    assert {e.method for e in sensitivity.expand()} == {"sac_lle"}
    assert set(sensitivity.search.space) == {"lle.window", "lle.lr_z", "lle.lr_w",
                                             "lle.lambda_rec"}
    assert sensitivity.num_trials == 48


def test_sampled_trials_are_labelled_and_tagged_with_their_values():
    from lle_service.orchestration.sweep.search import random_configs, search_meta
    from lle_service.orchestration.sweep.specs import config_id, search_tags, trial_experiment

    sweep = Sweep.model_validate(sampled_sweep())
    draw = random_configs(sweep)[0]
    meta = {"name": sweep.name, "base": json.dumps(sweep.base), "axes": ["method", "seed"],
            "search": search_meta(sweep), "scheduler": None}
    config = {"method": "sac_lle", "seed": 1, **draw}
    label, experiment = trial_experiment(config, meta)
    assert experiment.sac.tau == draw["sac.tau"] and experiment.lle.window == draw["lle.window"]
    assert experiment.protocol.batch_size == draw["protocol.batch_size"]
    assert label.startswith("Pendulum-v1-sac_lle-s1-sac.tau=") and f"{draw['sac.tau']:.4g}" in label
    tags = search_tags(config, meta)
    assert json.loads(tags["sampled.sac.tau"]) == draw["sac.tau"]
    assert tags["search.config_id"] == config_id(draw)
    assert tags["search.config_id"] == search_tags({**config, "seed": 0}, meta)["search.config_id"]
    assert json.loads(tags["search.space"])["sac.tau"] == {"loguniform": [0.001, 0.05]}
    assert tags["search.algorithm"] == "random"


def test_bounds_are_validated_through_the_experiment_schema():
    """Each bound (and each choice) of every sampled path, at every grid point: one line
    per path, naming it and what its field allows."""
    space = {"sac.tau": {"loguniform": [0.001, 2.0]},            # tau in (0, 1]
             "lle.window": {"uniform": [3, 7]},                   # an integer field
             "sac.gamma": {"choice": [0.9, 0.99, 1.0]},           # gamma < 1
             "protocol.batch_size": {"randint": [16, 64]}}        # fine
    sweep = Sweep.model_validate(sampled_sweep(search={"num_samples": 2, "space": space}))
    with pytest.raises(ConfigError) as err:
        sweep.grid_points()
    assert err.value.errors == [
        "<sweep>: search.space.sac.tau: loguniform bound 2.0 is outside sac.tau's range: "
        "Input should be less than or equal to 1",
        "<sweep>: search.space.lle.window: lle.window takes integers; uniform draws "
        "fractions: use randint, qrandint or choice (got [3, 7])",
        "<sweep>: search.space.sac.gamma: choice 1.0 is outside sac.gamma's range: Input "
        "should be less than 1",
    ]


# --------------------------------------------------------------------------------------
# Optuna, one study per group, resumable
# --------------------------------------------------------------------------------------


def optuna_sweep(**search) -> Sweep:
    return Sweep.model_validate({
        "name": "tpe", "base": TINY_BASE, "grid": {"method": ["sac", "sac_lle"], "seed": [0, 1]},
        "search": {"num_samples": 3, "seed": 3, "algorithm": "optuna",
                   "space": {"sac.tau": {"loguniform": [0.001, 0.05]},
                             "lle.window": {"choice": [3, 5, 7]}}, **search}})


def test_optuna_search_runs_each_suggestion_on_every_seed_and_restores(tmp_path):
    """The searcher alone (as Tune drives it): every group (method) gets num_samples
    configurations, each on both seeds, told the seeds' mean; saved halfway and restored
    into a fresh searcher, it neither repeats nor loses one."""
    from lle_service.config import sweep_axes
    from lle_service.orchestration.sweep.search import tune_search

    def drive(searcher, start: int, stop: int, trials: list) -> None:
        for i in range(start, stop):
            config = searcher.suggest(f"t{i}")
            assert isinstance(config, dict), config
            trials.append((f"t{i}", config))
            score = -abs(math.log10(config["sac.tau"]) + 2)  # best near tau = 0.01
            searcher.on_trial_result(f"t{i}", {"eval/episode_return_mean": score})
            searcher.on_trial_complete(f"t{i}", {"done": True})

    sweep = optuna_sweep()
    setup = tune_search(sweep, sweep_axes(sweep))
    assert setup.param_space == {} and setup.num_samples == 12
    trials: list = []
    drive(setup.search_alg, 0, 6, trials)
    saved = tmp_path / "searcher.pkl"
    setup.search_alg.save(str(saved))
    fresh = tune_search(sweep, sweep_axes(sweep)).search_alg
    fresh.restore(str(saved))
    drive(fresh, 6, 12, trials)
    assert fresh.suggest("t12") == "FINISHED"
    configs = [c for _, c in trials]
    assert {(c["method"], c["seed"]) for c in configs} == {
        ("sac", 0), ("sac", 1), ("sac_lle", 0), ("sac_lle", 1)}
    for method in ("sac", "sac_lle"):
        mine = [c for c in configs if c["method"] == method]
        drawn = {(c["sac.tau"], c["lle.window"]) for c in mine}
        assert len(mine) == 6 and len(drawn) == 3  # 3 configurations x 2 seeds, none twice
        for values in drawn:
            seeds = sorted(c["seed"] for c in mine if (c["sac.tau"], c["lle.window"]) == values)
            assert seeds == [0, 1]
    # The same study seed: both methods start from the same first configuration.
    firsts = {m: next(c for c in configs if c["method"] == m) for m in ("sac", "sac_lle")}
    assert firsts["sac"]["sac.tau"] == firsts["sac_lle"]["sac.tau"]
    study = fresh.searchers[0].searcher._ot_study
    assert len(study.trials) == 3 and all(t.state.name == "COMPLETE" for t in study.trials)


# --------------------------------------------------------------------------------------
# fANOVA importance
# --------------------------------------------------------------------------------------

SPACE = {"sac.tau": {"loguniform": [0.001, 0.1]}, "lle.lr_z": {"uniform": [0.0, 1.0]}}


def synthetic_trials(n: int, seed: int = 0) -> list[tuple[dict, float]]:
    """The score is driven by sac.tau (a peak at 0.01 in log space); lle.lr_z is noise."""
    rng = np.random.default_rng(seed)
    out = []
    for _ in range(n):
        tau = float(np.exp(rng.uniform(np.log(0.001), np.log(0.1))))
        noise = float(rng.uniform(0.0, 1.0))
        out.append(({"sac.tau": tau, "lle.lr_z": noise},
                    -100.0 * (math.log10(tau) + 2.0) ** 2 + float(rng.normal(0.0, 1.0))))
    return out


def test_fanova_ranks_the_hyperparameter_that_drives_the_score_first():
    from lle_service.report.importance import MIN_IMPORTANCE_TRIALS, fanova_importance

    result = fanova_importance(synthetic_trials(40), SPACE, seed=0)
    assert [p for p, _ in result.ranking] == ["sac.tau", "lle.lr_z"]
    assert result.ranking[0][1] > 0.9 and result.trials == 40 and result.note is None
    assert math.isclose(sum(v for _, v in result.ranking), 1.0)
    assert fanova_importance(synthetic_trials(40), SPACE, seed=0) == result  # seeded
    few = fanova_importance(synthetic_trials(8), SPACE, seed=0)
    assert few.trials == 8 and str(MIN_IMPORTANCE_TRIALS) in few.note
    assert fanova_importance(synthetic_trials(1), SPACE).ranking == []


@pytest.mark.integration
def test_the_report_ranks_importance_from_mlflow_runs(mlflow_server, tmp_path):
    """Synthetic sampled runs in MLflow, tagged as a sampled trial is: the report's tuning
    table picks the best configuration, its sensitivity section ranks sac.tau first."""
    from lle_service.orchestration.sweep.specs import config_id

    client = MlflowClient(tracking_uri=mlflow_server)
    experiment_id = client.create_experiment("synthetic-search")
    space = json.dumps(SPACE, sort_keys=True)
    trials = synthetic_trials(24, seed=1)
    for i, (values, score) in enumerate(trials):
        for method in ("sac", "sac_lle"):
            tags = {"env": "Pendulum-v1", "method": method, "seed": str(i % 2),
                    "protocol": "default", "sweep_id": "synthetic-search-1",
                    "search.algorithm": "random", "search.metric": "eval/episode_return_mean",
                    "search.mode": "max", "search.config_id": config_id(values),
                    "search.space": space,
                    **{f"sampled.{p}": json.dumps(v) for p, v in values.items()}}
            run = client.create_run(experiment_id, run_name=f"{method}-{i}", tags=tags)
            params = {"env.name": "Pendulum-v1", "method": method, "seed": str(i % 2),
                      "sac.tau": str(values["sac.tau"]), "lle.lr_z": str(values["lle.lr_z"])}
            offset = 5.0 if method == "sac_lle" else 0.0
            client.log_batch(run.info.run_id, params=[Param(k, v) for k, v in params.items()],
                             metrics=[Metric("eval/episode_return_mean", score + offset + s,
                                             1_700_000_000_000 + s, step)
                                      for s, step in enumerate((1000, 2000))])
            client.set_terminated(run.info.run_id, "FINISHED")
    out = tmp_path / "report"
    assert main(["report", "--experiment", "synthetic-search", "--tracking-uri", mlflow_server,
                 "--out", str(out), "--bootstrap-reps", "50", "--no-checkpoints",
                 "--no-log"]) == 0
    importance = read_csv(out / "tables" / "importance.csv")
    for method in ("sac", "sac_lle"):
        ranked = [r for r in importance if r["method"] == method]
        assert [r["param"] for r in ranked] == ["sac.tau", "lle.lr_z"], ranked
        assert float(ranked[0]["importance"]) > 0.8 and ranked[0]["trials"] == "24"
    best = {r["method"]: r for r in read_csv(out / "tables" / "tuning_best.csv")}
    top = max(trials, key=lambda t: t[1] + 1.0)  # each config has one seed here
    assert best["sac"]["config_id"] == config_id(top[0])
    assert best["sac"]["n"] == "1" and best["sac"]["configs_tried"] == "24"
    # Only the best configuration's run stands for each method in the other sections.
    runs = read_csv(out / "tables" / "runs.csv")
    included = [r for r in runs if r["included"] == "yes"]
    assert sorted(r["method"] for r in included) == ["sac", "sac_lle"]
    assert sum("not the best of" in r["reason"] for r in runs) == 2 * 23
    bins = read_csv(out / "tables" / "sampled_sensitivity.csv")
    assert {r["param"] for r in bins} == {"sac.tau", "lle.lr_z"}
    assert sum(int(r["n"]) for r in bins if r["param"] == "sac.tau"
               and r["method"] == "sac") == 24
    page = (out / "index.html").read_text()
    assert "Sampled hyperparameters: sensitivity and importance" in page
    assert (out / "figures" / "sampled_sensitivity_Pendulum-v1.png").exists()


# --------------------------------------------------------------------------------------
# Real sweeps: ASHA on Pendulum, and an Optuna sweep interrupted and resumed
# --------------------------------------------------------------------------------------

#: Two configurations: a 50-step horizon (returns near -300 after 200 env steps) and a
#: 200-step one (returns near -1,000): ASHA at its first rung (one evaluation, 200 env steps,
#: reduction factor 2) stops the long-horizon trials, whatever the training noise. Search
#: seed 1 draws the short horizon first (checked below).
ASHA_SWEEP = {
    "name": "asha-sweep",
    "base": TINY_BASE,
    "grid": {"seed": [0, 1]},
    "search": {"num_samples": 2, "seed": 1, "space": {
        "protocol.horizon": {"choice": [50, 200]},
        "sac.tau": {"loguniform": [0.002, 0.02]}}},
    "scheduler": {"type": "asha", "grace_env_steps": 200, "reduction_factor": 2},
    "max_concurrent_trials": 1,  # trials reach the rung one after the other
    "checkpoint": {"every_iterations": 2},
}


@pytest.mark.integration
def test_asha_stops_trials_and_the_report_never_averages_them(ray_local, mlflow_server,
                                                               in_tmp_cwd):
    from lle_service.orchestration.sweep.driver import run_sweep
    from lle_service.orchestration.sweep.search import random_configs

    sweep = Sweep.model_validate(ASHA_SWEEP)
    draws = random_configs(sweep)
    assert [d["protocol.horizon"] for d in draws] == [50, 200]
    t0 = time.monotonic()
    result = run_sweep(sweep, tracking_uri=mlflow_server, storage=str(in_tmp_cwd / "tune"),
                       say=lambda line: None)
    print(f"ASHA sweep: {time.monotonic() - t0:.0f} s")
    assert result.ok and len(result.trials) == 4, result.trials
    client = MlflowClient(tracking_uri=mlflow_server)
    runs = client.search_runs([client.get_experiment_by_name("asha-sweep").experiment_id])
    assert len(runs) == 4
    by = {(json.loads(r.data.tags["sampled.protocol.horizon"]), r.data.tags["seed"]): r
          for r in runs}
    for (horizon, seed), run in by.items():  # the values Tune drew are the file's
        draw = draws[0 if horizon == 50 else 1]
        assert json.loads(run.data.tags["sampled.sac.tau"]) == draw["sac.tau"]
        assert float(run.data.params["sac.tau"]) == draw["sac.tau"]
        assert run.data.params["protocol.horizon"] == str(horizon)
    for seed in ("0", "1"):
        long = by[(200, seed)]
        assert long.info.status == "KILLED", long.data.tags
        assert long.data.tags["lle_service.end_reason"] == "early_stopped"
        assert long.data.tags["lle_service.early_stopped_by"] == "asha"
        assert long.data.tags["lle_service.stopped_at_env_steps"] == "200"
        assert "lle_service.stopped_by" not in long.data.tags  # not an interrupt
    first = by[(50, "0")]  # first at every rung: never stopped
    assert first.info.status == "FINISHED" and first.data.tags["final_env_steps"] == "400"
    assert "lle_service.end_reason" not in first.data.tags
    stopped_ids = {t["trial_id"] for t in result.trials if t["early_stopped"]}
    assert {by[(200, s)].data.tags["trial_id"] for s in ("0", "1")} <= stopped_ids

    out = in_tmp_cwd / "report"
    assert main(["report", "--sweep-id", result.sweep_id, "--tracking-uri", mlflow_server,
                 "--out", str(out), "--bootstrap-reps", "20", "--no-checkpoints",
                 "--no-log"]) == 0
    rows = read_csv(out / "tables" / "runs.csv")
    reasons = {r["run_id"]: r["reason"] for r in rows}
    for seed in ("0", "1"):
        assert reasons[by[(200, seed)].info.run_id].startswith(
            "early stopped by asha at 200 env steps")
    included = {r["run_id"] for r in rows if r["included"] == "yes"}
    assert first.info.run_id in included
    assert not included & {by[(200, s)].info.run_id for s in ("0", "1")}
    (best,) = read_csv(out / "tables" / "tuning_best.csv")
    completed = [s for s in ("0", "1") if by[(50, s)].info.status == "FINISHED"]
    assert best["config_id"] == first.data.tags["search.config_id"]
    assert best["completed_seeds"] == " ".join(completed) and best["configs_tried"] == "2"
    stopped = read_csv(out / "tables" / "early_stopped.csv")
    assert {r["run_id"] for r in stopped} >= {by[(200, s)].info.run_id for s in ("0", "1")}
    scores = read_csv(out / "tables" / "final_scores.csv")
    assert {r["run_id"] for r in scores} <= included  # no stopped trial's score
    note = read_csv(out / "tables" / "importance.csv")[0]["note"]
    assert any(why in note for why in ("fewer than 20", "nothing to fit", "nothing to rank"))


@pytest.mark.integration
def test_an_optuna_sweep_interrupted_by_sigint_resumes_without_repeating_a_draw(tmp_path):
    from test_security_signals import Command, assert_one_clean_line

    uri = f"sqlite:///{tmp_path / 'mlflow.db'}"
    sweep = {"name": "optuna-resume", "base": {**TINY_BASE, "stop": {"env_steps": 600}},
             "grid": {"seed": [0, 1]},
             "search": {"algorithm": "optuna", "num_samples": 2, "seed": 0,
                        "space": {"sac.tau": {"loguniform": [0.001, 0.05]},
                                  "protocol.actor_lr": {"loguniform": [1.0e-4, 1.0e-3]}}},
             "max_concurrent_trials": 1, "checkpoint": {"every_iterations": 1000}}
    path = tmp_path / "sweep.yaml"
    path.write_text(yaml.safe_dump(sweep))
    argv = ["sweep", str(path), "--tracking-uri", uri, "--storage", str(tmp_path / "storage")]
    client = MlflowClient(tracking_uri=uri)

    def runs():
        experiment = client.get_experiment_by_name("optuna-resume")
        return client.search_runs([experiment.experiment_id]) if experiment else []

    cmd = Command(argv, tmp_path)
    cmd.wait_for("sweep optuna-resume-")
    deadline = time.monotonic() + 600
    while True:  # the first trial finished, the second one trains
        found = runs()
        # max_concurrent_trials (Tune's ConcurrencyLimiter around the searcher): one at a time
        assert sum(r.info.status == "RUNNING" for r in found) <= 1
        training = [r for r in found if r.info.status == "RUNNING"
                    and client.get_metric_history(r.info.run_id, "env_steps")]
        if any(r.info.status == "FINISHED" for r in found) and training:
            break
        assert time.monotonic() < deadline and cmd.proc.poll() is None, cmd.output()
        time.sleep(1)
    since = len(cmd.err)
    cmd.proc.send_signal(signal.SIGINT)
    assert cmd.finish() == 130, cmd.output()
    assert_one_clean_line(cmd, "sweep", "SIGINT", since)
    before = runs()
    assert len(before) < 4 and any(r.info.status == "KILLED" for r in before)

    resumed = Command([*argv, "--resume"], tmp_path)
    assert resumed.finish(timeout_s=900) == 0, resumed.output()
    after = runs()
    assert len(after) == 4 and {r.info.status for r in after} == {"FINISHED"}
    drawn = [(r.data.tags["sampled.sac.tau"], r.data.tags["sampled.protocol.actor_lr"],
              r.data.tags["seed"]) for r in after]
    assert len(set(drawn)) == 4  # no trial drawn twice
    configs = {(tau, lr) for tau, lr, _ in drawn}
    assert len(configs) == 2  # the right count: num_samples configurations ...
    for config in configs:  # ... each on both seeds
        assert sorted(s for tau, lr, s in drawn if (tau, lr) == config) == ["0", "1"]
    assert {r.data.tags["search.algorithm"] for r in after} == {"optuna"}
    text = "\n".join(resumed.out)
    summary, _ = json.JSONDecoder().raw_decode(text[text.index('{\n  "sweep_id"'):])
    assert len(summary["trials"]) == 4  # Tune's own count: no fifth trial after the resume
