"""A sweep's ``scheduler`` block as a Ray Tune trial scheduler: ASHA or the median stopping
rule on the evaluation return against env steps (``timesteps_total`` in a trial's Tune
result, ``trainable._tune_result``; the metric is there only on rows with a fresh
evaluation, so a rung compares evaluations, never a value carried over).

A trial a scheduler stops ends TERMINATED in Tune; the driver's MLflow bookkeeping
(``mlflow_status``) tells it from a completed one by its last result (``done_training``
false) and ends its run KILLED with ``lle_service.end_reason = early_stopped``.
"""

from __future__ import annotations

from typing import Any

from ray.tune.schedulers import ASHAScheduler, MedianStoppingRule, TrialScheduler

from lle_service.config import Experiment, Sweep

#: The Tune result key of a trial's env steps.
TIME_ATTR = "timesteps_total"
#: Tune's defaults, stated where the file leaves them out.
DEFAULT_REDUCTION_FACTOR = 4
DEFAULT_MIN_SAMPLES = 3


class NeverPausingMedianStoppingRule(MedianStoppingRule):
    """Tune's median stopping rule, except that a trial with too few others to compare to
    keeps running instead of being paused for a pending one: a paused trial restarts from
    its last periodic checkpoint with an empty replay buffer (``store_buffer`` off), which
    is no longer the run it was."""

    def _on_insufficient_samples(self, tune_controller: Any, trial: Any, time: float) -> str:
        return TrialScheduler.CONTINUE


def tune_scheduler(sweep: Sweep, experiments: list[Experiment]) -> TrialScheduler | None:
    """The Tune scheduler of ``sweep`` (None without one); ``experiments``: its grid's."""
    config = sweep.scheduler
    if config is None:
        return None
    if config.type == "asha":
        return ASHAScheduler(
            time_attr=TIME_ATTR, metric=config.metric, mode=config.mode,
            grace_period=config.grace_env_steps,
            reduction_factor=config.reduction_factor or DEFAULT_REDUCTION_FACTOR,
            max_t=config.max_env_steps or max(e.stop.env_steps for e in experiments))
    return NeverPausingMedianStoppingRule(
        time_attr=TIME_ATTR, metric=config.metric, mode=config.mode,
        grace_period=config.grace_env_steps,
        min_samples_required=config.min_samples_required or DEFAULT_MIN_SAMPLES)
