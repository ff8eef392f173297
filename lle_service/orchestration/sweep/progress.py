"""What a running sweep prints: one table of its trials (name, status, env steps, training and
evaluation return, env steps/s), at most 120 columns wide, as a Tune progress reporter.

Tune's default output engine takes no reporter: it prints a box per trial when it starts (its
config) and when it ends (every key of its last result, our bookkeeping included: the MLflow
run id, the ``overhead/`` timings, ``done_training``), and its table shows every grid axis,
iteration and time columns and the first four numeric result keys (165 columns for the quick
start), a not-yet-measured value as ``nan``. With ``RAY_AIR_NEW_OUTPUT=0`` (``driver.run_sweep``
sets it) Tune uses the reporter of ``RunConfig.progress_reporter`` instead, and at
``verbose=1`` prints nothing else. Tune's own ``CLIReporter`` always adds an ``ip:pid`` column
and prints NaN as ``nan``, hence this one. The results themselves keep every key: Tune's
``result.json`` and ``progress.csv`` of each trial hold them.
"""

from __future__ import annotations

import math
import numbers
import time
from pathlib import Path
from typing import Any

#: The widest line the table may have (a terminal, a CI log viewer).
TABLE_WIDTH = 120
#: The table is printed when a trial changes status (at most every MIN_GAP_S) and at least
#: every HEARTBEAT_S while the sweep runs (as often as Tune's default engine).
HEARTBEAT_S = 30.0
MIN_GAP_S = 5.0
#: Rows of a table while the sweep runs (a paper sweep has hundreds of trials): the running
#: ones first, then failed, paused, finished, pending; the final table has every trial.
MAX_ROWS = 20

#: (key of the trial's Tune result (``trainable._tune_result``), header, format), after the
#: trial's name and status.
COLUMNS = (
    ("timesteps_total", "env steps", "{:,.0f}"),
    ("episode_reward_mean", "train return", "{:.2f}"),
    ("eval_return", "eval return", "{:.2f}"),
    ("env_steps_per_s", "env steps/s", "{:.1f}"),
)
#: The order statuses are counted in, as Tune names them.
STATUSES = ("RUNNING", "PENDING", "PAUSED", "TERMINATED", "ERROR")
_SHOWN_FIRST = ("RUNNING", "ERROR", "PAUSED", "TERMINATED", "PENDING")
_GAP = "  "


def cell(value: Any, fmt: str) -> str:
    """``value`` formatted, or blank where there is no number yet (no evaluation before the
    first one: NaN; no episode finished yet; not reported)."""
    if isinstance(value, bool) or not isinstance(value, numbers.Real):
        return ""
    value = float(value)
    return fmt.format(value) if math.isfinite(value) else ""


def _shorten(name: str, width: int) -> str:
    """``name`` in ``width`` characters: its start and end (env, method ... the last axes)."""
    if len(name) <= width:
        return name
    if width <= 3:
        return name[:width]
    head = (width - 3 + 1) // 2
    return name[:head] + "..." + name[len(name) - (width - 3 - head):]


def trial_table(rows: list[tuple[str, str, dict[str, Any]]],
                width: int = TABLE_WIDTH) -> list[str]:
    """The lines of the table of ``rows`` (name, status, last result); no line is wider than
    ``width``: a longer trial name is shortened in the middle."""
    headers = ["trial", "status", *(header for _, header, _ in COLUMNS)]
    body = [[name, status, *(cell(result.get(key), fmt) for key, _, fmt in COLUMNS)]
            for name, status, result in rows]
    widths = [max([len(headers[i])] + [len(row[i]) for row in body])
              for i in range(len(headers))]
    widths[0] = max(len(headers[0]), min(
        widths[0], width - sum(widths[1:]) - len(_GAP) * (len(headers) - 1)))

    def line(values: list[str]) -> str:
        name, status, *numbers_ = values
        parts = [_shorten(name, widths[0]).ljust(widths[0]), status.ljust(widths[1])]
        parts += [v.rjust(w) for v, w in zip(numbers_, widths[2:])]
        return _GAP.join(parts).rstrip()

    return [line(headers), *(line(row) for row in body)]


def shown_trials(trials: list[Any], max_rows: int = MAX_ROWS) -> list[Any]:
    """The ``max_rows`` trials a running sweep's table shows (all if there are no more), in
    grid order."""
    if len(trials) <= max_rows:
        return list(trials)
    rank = {status: i for i, status in enumerate(_SHOWN_FIRST)}
    first = sorted(trials, key=lambda t: (rank.get(t.status, len(rank)), t.trial_id))
    return sorted(first[:max_rows], key=lambda t: t.trial_id)


def _elapsed(seconds: float) -> str:
    seconds = int(max(seconds, 0))
    hours, rest = divmod(seconds, 3600)
    minutes, secs = divmod(rest, 60)
    if hours:
        return f"{hours}h {minutes}min {secs}s"
    return f"{minutes}min {secs}s" if minutes else f"{secs}s"


def _error_file(trial: Any) -> str:
    """The trial's error file in the sweep's storage (where the user looks; Tune's own
    ``error_file`` is its staging copy under /tmp/ray), relative to the working folder
    where it is under it."""
    if not trial.path:
        return trial.error_file
    path = Path(trial.path, Path(trial.error_file).name)
    try:
        return str(path.relative_to(Path.cwd()))
    except ValueError:
        return str(path)


class _TrialTable:
    """The reporter: Tune calls ``should_report`` after every step of its loop and, when it
    says so, ``report`` (and once more with ``done`` at the end)."""

    def __init__(self) -> None:
        self._start = time.time()
        self._last_report = -math.inf
        self._reported_statuses: tuple[str, ...] | None = None

    def setup(self, start_time: float | None = None, **kwargs: Any) -> None:
        if start_time is not None:
            self._start = start_time

    def should_report(self, trials: list[Any], done: bool = False) -> bool:
        now = time.monotonic()
        since = now - self._last_report
        statuses = tuple(t.status for t in trials)
        changed = statuses != self._reported_statuses
        if not done and trials and all(s in ("TERMINATED", "ERROR") for s in statuses):
            return False  # the final table (done) follows: not the same table twice
        if done or since >= HEARTBEAT_S or (changed and since >= MIN_GAP_S):
            self._last_report, self._reported_statuses = now, statuses
            return True
        return False

    def report(self, trials: list[Any], done: bool, *sys_info: str) -> None:
        trials = sorted(trials, key=lambda t: t.trial_id)  # grid order: rows never move
        counts = {s: sum(t.status == s for t in trials) for s in STATUSES}
        status = " | ".join(f"{n} {s}" for s, n in counts.items() if n)
        lines = ["", f"Trial status: {status or 'no trials'}; "
                     f"{'ran' if done else 'running'} for {_elapsed(time.time() - self._start)}"]
        # Tune passes its scheduler's description and the resources in use: the latter only.
        lines += [info for info in sys_info if "resource" in str(info).lower()]
        shown = trials if done else shown_trials(trials)
        lines += trial_table([(str(t), t.status, t.last_result or {}) for t in shown])
        if len(shown) < len(trials):
            ids = {t.trial_id for t in shown}
            hidden = {s: sum(t.status == s and t.trial_id not in ids for t in trials)
                      for s in STATUSES}
            lines.append(f"... {len(trials) - len(shown)} more trial(s): "
                         + ", ".join(f"{n} {s}" for s, n in hidden.items() if n))
        if done:  # the last error of each trial that failed, retried or not
            lines += [f"{t}: {t.run_metadata.num_failures} failure(s), see {_error_file(t)}"
                      for t in trials if t.error_file]
        print("\n".join(lines), flush=True)


def trial_table_reporter() -> Any:
    """A ``ray.tune.ProgressReporter`` printing ``trial_table`` (built here so that importing
    this module does not import Ray Tune)."""
    from ray.tune import ProgressReporter

    klass = type("TrialTableReporter", (_TrialTable, ProgressReporter), {})
    return klass()
