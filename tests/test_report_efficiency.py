"""The report's env steps to a level and its power numbers, without MLflow (fast): the first
crossing and its censoring against a trimmed mean from scipy, the smallest detectable
difference against statsmodels' power solvers and a noncentral t written here, the Welch
standard error and degrees of freedom against scipy's Welch test and the formula written
here, the --level-fractions option."""

from __future__ import annotations

import argparse
import math

import numpy as np
import pytest
import scipy.stats
from statsmodels.stats.power import NormalIndPower, TTestIndPower

from lle_service.report import stats

Z_SUM = scipy.stats.norm.ppf(0.975) + scipy.stats.norm.ppf(0.8)  # 1.960 + 0.842


def test_first_crossing_is_the_first_evaluated_step_at_the_level_within_the_budget():
    series = stats.Series(np.array([1000.0, 2000.0, 3000.0, 4000.0]),
                          np.array([0.1, 0.6, 0.4, 0.9]))
    assert stats.first_crossing(series, 0.5, 4000) == stats.Crossing(2000.0, False)
    assert stats.first_crossing(series, 0.6, 4000) == stats.Crossing(2000.0, False)  # >=
    assert stats.first_crossing(series, 0.7, 4000) == stats.Crossing(4000.0, False)
    # Reached only after the budget: censored at the budget, not at the step it got there.
    assert stats.first_crossing(series, 0.7, 3000) == stats.Crossing(3000.0, True)
    assert stats.first_crossing(series, 2.0, 4000) == stats.Crossing(4000.0, True)
    # Between two evaluations counts at the later one: never interpolated.
    assert stats.first_crossing(series, 0.55, 4000).step == 2000.0


@pytest.mark.parametrize("total", range(1, 14))
def test_censoring_leaves_the_iqm_exact_only_within_the_trimmed_quarter(total):
    """Censored values (true steps beyond the budget, recorded as the budget) against
    scipy's 25% trimmed mean of the true and of the recorded values."""
    rng = np.random.default_rng(total)
    budget = 10.0
    for censored in range(total + 1):
        reached = np.sort(rng.uniform(0, budget, total - censored))
        true = np.concatenate([reached, rng.uniform(budget + 1, budget + 5, censored)])
        recorded = np.concatenate([reached, np.full(censored, budget)])
        exact = math.isclose(scipy.stats.trim_mean(true, 0.25),
                             scipy.stats.trim_mean(recorded, 0.25), abs_tol=1e-12)
        assert stats.iqm_unaffected_by_censoring(censored, total) == exact, (censored, total)
        assert scipy.stats.trim_mean(recorded, 0.25) <= scipy.stats.trim_mean(true, 0.25) + 1e-12


@pytest.mark.parametrize("n, sd", [(3, 0.2), (5, 0.1), (10, 0.05), (30, 1.0)])
def test_minimum_detectable_difference_matches_statsmodels_two_sample_t_test(n, sd):
    """Equal seeds and SDs: the pooled and Welch tests agree (df = 2n - 2), and statsmodels
    solves Cohen's d; the difference is d x sd."""
    se = sd * math.sqrt(2 / n)
    got = stats.minimum_detectable_difference(se, 2 * n - 2)
    d = TTestIndPower().solve_power(effect_size=None, nobs1=n, alpha=0.05, power=0.8, ratio=1.0)
    assert got == pytest.approx(d * sd, rel=1e-4)
    # The z-test (df = inf) is statsmodels' normal solver and close to (z_.975 + z_.8) se.
    z = stats.minimum_detectable_difference(se)
    d_normal = NormalIndPower().solve_power(effect_size=None, nobs1=n, alpha=0.05, power=0.8,
                                            ratio=1.0)
    assert z == pytest.approx(d_normal * sd, rel=1e-4)
    assert z == pytest.approx(Z_SUM * se, rel=1e-4)
    assert got > z  # estimating the variance costs power


def test_minimum_detectable_difference_has_the_stated_power():
    """At the returned difference a two-sided t-test (noncentral t written here) rejects with
    probability 0.8; for other alpha and power too."""
    for se, df, alpha, power in ((0.05, 4.0, 0.05, 0.8), (2.0, 17.3, 0.01, 0.9),
                                 (1.0, 1.5, 0.05, 0.5)):
        delta = stats.minimum_detectable_difference(se, df, alpha=alpha, power=power)
        t = scipy.stats.t.ppf(1 - alpha / 2, df)
        rejects = (scipy.stats.nct.sf(t, df, delta / se)
                   + scipy.stats.nct.cdf(-t, df, delta / se))
        assert rejects == pytest.approx(power, abs=1e-6)
    assert stats.minimum_detectable_difference(0.0, 8) == 0.0
    assert math.isnan(stats.minimum_detectable_difference(math.nan, 8))
    assert math.isnan(stats.minimum_detectable_difference(0.1, math.nan))


def test_mean_difference_se_is_welchs_for_one_task_and_satterthwaites_across_tasks():
    rng = np.random.default_rng(0)
    x, y = rng.normal(0.6, 0.1, (5, 1)), rng.normal(0.4, 0.3, (7, 1))
    se, df = stats.mean_difference_se(x, y)
    welch = scipy.stats.ttest_ind(x[:, 0], y[:, 0], equal_var=False)
    assert se == pytest.approx((x.mean() - y.mean()) / welch.statistic, rel=1e-9)
    assert df == pytest.approx(welch.df, rel=1e-9)
    # Three tasks at different spreads: the difference of the across-task means.
    x = np.column_stack([rng.normal(0.5, s, 6) for s in (0.05, 0.2, 0.1)])
    y = np.column_stack([rng.normal(0.4, s, 6) for s in (0.1, 0.1, 0.3)])
    se, df = stats.mean_difference_se(x, y)
    parts = [np.var(m[:, j], ddof=1) / 6 / 9 for m in (x, y) for j in range(3)]
    assert se == pytest.approx(math.sqrt(sum(parts)), rel=1e-9)
    assert df == pytest.approx(sum(parts) ** 2 / sum(p ** 2 / 5 for p in parts), rel=1e-9)
    # The standard error of a difference of means is what a simulation of it gives.
    draws = rng.normal(0, 1, (20_000, 6, 3))
    sds_x, sds_y = np.array([0.05, 0.2, 0.1]), np.array([0.1, 0.1, 0.3])
    diffs = (draws * sds_x).mean(axis=(1, 2)) - (rng.normal(0, 1, (20_000, 6, 3)) * sds_y).mean(
        axis=(1, 2))
    se_true = math.sqrt(((sds_x ** 2 + sds_y ** 2) / 6).sum() / 9)
    assert diffs.std() == pytest.approx(se_true, rel=0.03)
    assert all(math.isnan(v) for v in stats.mean_difference_se(x[:1], y))


def test_se_from_ci_inverts_a_normal_interval():
    assert stats.se_from_ci(-1.959964, 1.959964) == pytest.approx(1.0, rel=1e-6)
    assert stats.se_from_ci(0.3, 0.5) == pytest.approx(0.1 / scipy.stats.norm.ppf(0.975))


def test_level_fractions_option():
    from lle_service.report.commands import _fractions

    assert stats.DEFAULT_LEVEL_FRACTIONS == (0.5, 0.8)
    assert _fractions("0.8,0.5") == (0.5, 0.8)
    assert _fractions("1") == (1.0,)
    for bad in ("0", "0.5,1.2", "half", ""):
        with pytest.raises(argparse.ArgumentTypeError):
            _fractions(bad)
