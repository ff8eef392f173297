"""The report's statistics, references and figures without MLflow (fast): rliable's
estimates through ``lle_service.report.stats`` against a trimmed mean and a stratified
bootstrap written here in numpy; the random-policy reference against a rollout written here
with gymnasium directly; the shipped reference table; evaluation curves with markers and
no band below five runs; the log-scale reconstruction-error histogram with its clipped tail."""

from __future__ import annotations

import json

import gymnasium as gym
import numpy as np
import pytest

from lle_service.report import references as refs
from lle_service.report import stats


def trimmed_mean(values: np.ndarray) -> np.ndarray | float:
    """IQM written here: sort the runs x tasks values (of each matrix of a [reps, runs,
    tasks] stack), drop floor(25%) at each end, average the rest."""
    x = np.asarray(values, dtype=float)
    flat = np.sort(x.reshape(len(x), -1) if x.ndim == 3 else x.reshape(1, -1))
    k = int(0.25 * flat.shape[1])
    out = flat[:, k:flat.shape[1] - k].mean(axis=1)
    return out if x.ndim == 3 else float(out[0])


def stratified_ci(matrix: np.ndarray, stat, reps: int = 20_000) -> tuple[float, float]:
    """95% percentile CI of ``stat`` (vectorised over [reps, runs, tasks]) from a stratified
    bootstrap written here: runs resampled with replacement within each task."""
    rng = np.random.default_rng(5)
    n, m = matrix.shape
    samples = matrix[rng.integers(0, n, size=(reps, n, m)), np.arange(m)]
    values = stat(samples)
    return float(np.percentile(values, 2.5)), float(np.percentile(values, 97.5))


def close(got: stats.IntervalEstimate, want: tuple[float, float]) -> bool:
    width = want[1] - want[0]
    return abs(got.low - want[0]) <= 0.15 * width and abs(got.high - want[1]) <= 0.15 * width


def test_aggregates_against_a_trimmed_mean_and_a_numpy_stratified_bootstrap():
    rng = np.random.default_rng(0)
    # Two tasks at very different levels: stratification matters for the CIs.
    matrix = np.column_stack([rng.normal(0.2, 0.05, 8), rng.normal(0.9, 0.2, 8)])
    est = stats.aggregate_estimates(matrix, stats.AGGREGATES, reps=4000, seed=3)
    assert est["iqm"].point == pytest.approx(trimmed_mean(matrix))
    assert est["mean"].point == pytest.approx(matrix.mean())
    assert est["median"].point == pytest.approx(np.median(matrix.mean(axis=0)))
    assert est["optimality_gap"].point == pytest.approx(1 - np.minimum(matrix, 1).mean())
    assert close(est["iqm"], stratified_ci(matrix, trimmed_mean))
    assert close(est["optimality_gap"],
                 stratified_ci(matrix, lambda m: 1 - np.minimum(m, 1).mean(axis=(1, 2))))
    pooled = stratified_ci(matrix.reshape(-1, 1), trimmed_mean)  # an unstratified bootstrap
    assert not close(est["iqm"], pooled)
    # The estimate does not depend on the caller's global RNG state (rliable uses it).
    np.random.seed(999)
    again = stats.aggregate_estimates(matrix, ("iqm",), reps=4000, seed=3)
    assert again["iqm"] == est["iqm"]


def test_iqm_curve_is_the_trimmed_mean_at_each_step():
    rng = np.random.default_rng(1)
    scores = rng.normal(size=(6, 2, 4)) + np.arange(4)
    point, low, high = stats.iqm_curve(scores, reps=2000, seed=0)
    for t in range(4):
        assert point[t] == pytest.approx(trimmed_mean(scores[..., t]))
        est = stats.IntervalEstimate(point[t], low[t], high[t])
        assert close(est, stratified_ci(scores[..., t], trimmed_mean))


def test_probability_of_improvement_is_rliables_mann_whitney():
    from rliable import metrics

    rng = np.random.default_rng(2)
    for nx, ny in ((5, 5), (2, 7), (4, 3)):
        x = rng.integers(0, 4, size=(nx, 3)).astype(float)  # ties included
        y = rng.integers(0, 4, size=(ny, 3)).astype(float)
        assert stats.improvement_probability(x, y)[0] == pytest.approx(
            metrics.probability_of_improvement(x, y))
    same = rng.normal(size=(4, 2))
    assert stats.improvement_probability(same, same)[0] == pytest.approx(0.5)


def test_minmax_is_refused_and_small_n_is_labelled():
    with pytest.raises(ValueError, match="--normalize minmax: min-max over the compared runs"):
        stats.check_normalization("minmax")
    with pytest.raises(ValueError, match="allowed: reference, none"):
        stats.check_normalization("zscore")
    stats.check_normalization("reference")
    assert stats.small_n_label(4) == "n=4 < 5: CI not meaningful"
    assert stats.small_n_label(5) == ""


def pendulum_random_returns(episodes: int, seed: int) -> list[float]:
    """The uniform-random policy on gymnasium's own Pendulum-v1 (not the service's env)."""
    env = gym.make("Pendulum-v1")
    out = []
    for i in range(episodes):
        rng = np.random.default_rng([seed, i])
        env.reset(seed=seed + i)
        total, done = 0.0, False
        while not done:
            action = rng.uniform(env.action_space.low, env.action_space.high)
            _, reward, terminated, truncated, _ = env.step(action.astype(np.float32))
            total += float(reward)
            done = terminated or truncated
        out.append(total)
    env.close()
    return out


def test_random_policy_reference_is_a_seeded_uniform_rollout():
    score, horizon = refs.measure_random_policy("Pendulum-v1", None, None, episodes=4, seed=11)
    expected = pendulum_random_returns(4, 11)
    assert horizon == 200 and score.episode_length == 200
    assert score.returns == pytest.approx(expected, rel=1e-5)
    assert score.return_mean == pytest.approx(np.mean(expected), rel=1e-5)
    assert score.success_rate is None
    again, _ = refs.measure_random_policy("Pendulum-v1", None, None, episodes=4, seed=11)
    assert again == score  # fixed seeds: reproducible


def test_the_shipped_table_covers_the_test_and_sweep_envs_and_reproduces():
    table = refs.load_table()
    by_key = {(e.env, e.horizon): e for e in table}
    pendulum = by_key[("Pendulum-v1", 200)]
    assert pendulum.upper.value == 0.0 and pendulum.usable
    fresh, _ = refs.measure_random_policy("Pendulum-v1", None, None,
                                          episodes=pendulum.random.episodes,
                                          seed=pendulum.random.seed)
    assert fresh.return_mean == pytest.approx(pendulum.random.return_mean, rel=1e-5)
    catch = by_key[("BlockCatchUnderarm-v0", 75)]
    assert catch.upper.value == 75.0 and catch.random.success_rate is not None
    lift = by_key[("Lift", 500)]  # the robosuite protocol's horizon
    assert lift.upper.value == 500.0 and lift.random.return_mean < lift.upper.value
    for entry in table:
        assert entry.measured["provenance.git_commit"] and entry.measured["version.mujoco"]
        assert len(entry.random.returns) == entry.random.episodes


def test_a_run_matches_a_reference_only_with_its_horizon_and_options(tmp_path):
    entry = refs.ReferenceEntry(
        env="Lift", horizon=500, options=refs.resolved_options("Lift", None),
        random=refs.RandomScore(1.0, 0.1, [1.0], 0.0, 1, 0, 500),
        upper=refs.upper_reference("Lift", {}, 500))
    path = refs.save_table([entry], tmp_path / "t.json")
    (loaded,) = refs.load_table(path)
    assert loaded == entry
    params = {"env.name": "Lift", "protocol.horizon": "500", "env.options.robot": "Panda",
              "env.options.controller": "BASIC",
              "env.options.obs_keys": json.dumps(["object-state", "robot0_proprio-state"]),
              "env.options.reward_shaping": "true", "env.options.control_freq": "20",
              "env.options.hard_reset": "false"}
    horizon, options = refs.run_configuration(params, "Lift")
    assert refs.find_reference([loaded], "Lift", horizon, options) == entry
    assert refs.find_reference([loaded], "Lift", 1000, options) is None
    sparse = {**options, "env.options.reward_shaping": "false"}
    assert refs.find_reference([loaded], "Lift", horizon, sparse) is None
    assert entry.normalize(1.0) == 0.0 and entry.normalize(500.0) == 1.0
    assert refs.run_configuration({"protocol.horizon": "null"}, "Pendulum-v1")[0] == 200


#: The candidate Gymnasium tasks of the next comparison: (env, registered horizon, upper, kind).
CANDIDATES = [("gymnasium:Reacher-v5", 50, -2.6, "published"),
              ("gymnasium:Pusher-v5", 100, -22.45, "published"),
              ("gymnasium:HalfCheetah-v5", 1000, 9634.89, "published"),
              ("gymnasium:FetchReachDense-v4", 50, 0.0, "maximum"),
              ("gymnasium:FetchPushDense-v4", 50, 0.0, "maximum")]


def test_the_shipped_table_has_the_gymnasium_candidates_at_their_registered_horizon():
    table = refs.load_table()
    by_key = {(e.env, e.horizon): e for e in table}
    for env, horizon, upper, kind in CANDIDATES:
        assert refs.default_horizon(env) == horizon  # what a run with protocol.horizon null gets
        entry = by_key[(env, horizon)]
        assert entry.random.episodes == 10 and entry.random.seed == 0
        assert entry.random.episode_length == horizon and entry.options == {}
        assert (entry.upper.value, entry.upper.kind) == (upper, kind) and entry.usable
        assert entry.random.return_mean < upper <= 0.0 or env.endswith("HalfCheetah-v5")
        params = {"env.name": env, "protocol.horizon": "null"}
        assert refs.find_reference(table, env, *refs.run_configuration(params, env)) is entry
    for entry in table:  # every stored upper is what the code derives now
        assert entry.upper == refs.upper_reference(entry.env, entry.options, entry.horizon)
    reacher = by_key[("gymnasium:Reacher-v5", 50)]
    fresh, _ = refs.measure_random_policy(reacher.env, None, None, episodes=10, seed=0)
    assert fresh.returns == pytest.approx(reacher.random.returns, rel=1e-6)


def test_published_upper_references_hold_only_where_they_were_reached():
    cheetah = refs.upper_reference("HalfCheetah-v5", {}, 1000)  # the built-in is the same id
    assert cheetah == refs.upper_reference("gymnasium:HalfCheetah-v5", {}, 1000)
    assert cheetah.kind == "published" and "docs.cleanrl.dev" in cheetah.source
    other_horizon = refs.upper_reference("gymnasium:HalfCheetah-v5", {}, 500)
    assert other_horizon.value is None and other_horizon.kind == "none"
    options = refs.upper_reference("gymnasium:FetchReachDense-v4", {"reward_type": "sparse"}, 50)
    assert options.value is None  # make kwargs can change the reward
    assert refs.upper_reference("gymnasium:Pendulum-v1", {}, 200).value == 0.0
    assert refs.upper_reference("gymnasium:Hopper-v5", {}, 1000).value is None


def test_normalisation_with_negative_references_increases_with_the_score():
    random_mean, upper = -43.3, -2.6  # Reacher-like: both returns negative
    entry = refs.ReferenceEntry(
        env="gymnasium:Reacher-v5", horizon=50, options={},
        random=refs.RandomScore(random_mean, 3.0, [random_mean], None, 1, 0, 50),
        upper=refs.UpperReference(upper, "test", "published"))
    scores = np.array([-60.0, -43.3, -20.0, -3.75, -2.6, -1.0])
    want = (scores - (-43.3)) / ((-2.6) - (-43.3))  # the formula, written here
    got = np.array([entry.normalize(float(x)) for x in scores])
    assert got == pytest.approx(want)
    assert np.all(np.diff(got) > 0) and got[1] == pytest.approx(0.0) and got[4] == 1.0
    assert got[-1] > 1.0  # better than the published score
    # An upper reference at or below the random policy's would reverse the order: not usable.
    for bad in (random_mean, -50.0):
        below = refs.ReferenceEntry(entry.env, 50, {}, entry.random,
                                    refs.UpperReference(bad, "test", "published"))
        assert not below.usable
        with pytest.raises(AssertionError):
            below.normalize(-10.0)


def test_an_upper_reference_without_a_kind_loads_as_before(tmp_path):
    old = {"env": "Pendulum-v1", "horizon": 200, "options": {},
           "random": {"return_mean": -1200.0, "return_std": 300.0, "returns": [-1200.0],
                      "success_rate": None, "episodes": 1, "seed": 0, "episode_length": 200},
           "upper": {"value": 0.0, "source": "bound"}, "measured": {}}
    none = {**old, "env": "X", "upper": {"value": None, "source": "none known"}}
    path = tmp_path / "t.json"
    path.write_text(json.dumps({"format": 1, "entries": [old, none]}))
    bound, missing = refs.load_table(path)
    assert bound.upper == refs.UpperReference(0.0, "bound", "maximum") and bound.usable
    assert missing.upper.kind == "none" and not missing.usable
    (again,) = refs.load_table(refs.save_table([bound], tmp_path / "u.json"))
    assert again == bound and json.loads((tmp_path / "u.json").read_text())[
        "entries"][0]["upper"]["kind"] == "maximum"
    path.write_text(json.dumps({"format": 1, "entries": [
        {**old, "upper": {"value": 1.0, "source": "x", "kind": "guess"}}]}))
    with pytest.raises(ValueError, match="kind 'guess'"):
        refs.load_table(path)


def test_evaluation_curves_have_markers_and_no_band_below_five_runs():
    import matplotlib.pyplot as plt
    from matplotlib.collections import PolyCollection

    from lle_service.report.plots import Curve, draw_curves

    grid = np.array([1000.0, 2000.0, 3000.0])
    series = [stats.Series(grid, grid / 1000 + i) for i in range(5)]
    five = stats.evaluation_curve_stats(series, grid)
    two = stats.evaluation_curve_stats(series[:2], grid)
    fig, ax = plt.subplots()
    draw_curves(ax, [Curve("sac", "sac", 5, five), Curve("concat", "concat", 2, two)],
                {"sac": "blue", "concat": "green"}, "return", "t", markers=True)
    assert [line.get_marker() for line in ax.lines] == ["o", "o"]
    assert list(ax.lines[0].get_xdata()) == list(grid)
    bands = [c for c in ax.collections if isinstance(c, PolyCollection)]
    assert len(bands) == 1  # only the 5-run line has a band
    labels = [t.get_text() for t in ax.get_legend().get_texts()]
    assert labels == ["sac (n=5)", "concat (n=2 < 5: no CI)"]
    assert ax.get_xlabel() == "environment steps"
    plt.close(fig)


def test_reconstruction_error_histogram_is_log_scaled_with_its_tail_marked(tmp_path):
    from lle_service.report.plots import histogram_bins, histogram_figure

    rng = np.random.default_rng(0)
    errors = {"sac": rng.lognormal(-3, 1, 300),
              "sac_lle": np.concatenate([rng.lognormal(-9, 1, 290), np.zeros(4), np.full(6, 1e3)])}
    pooled = np.concatenate(list(errors.values()))
    bins, low, top = histogram_bins(pooled)
    assert top == pytest.approx(np.quantile(pooled, 0.99)) and low == pooled[pooled > 0].min()
    assert np.allclose(np.diff(np.log(bins)), np.log(bins[1] / bins[0]))  # log-spaced
    png = histogram_figure(errors, {"sac": "blue", "sac_lle": "red"}, "title",
                           tmp_path / "h.png")
    svg = png.with_suffix(".svg").read_text()
    above = int((errors["sac_lle"] > top).sum())
    assert f"{above} clipped &gt; {top:.2g}, 4 zero" in svg
    assert "clipped tail" in svg and "log scale" in svg
