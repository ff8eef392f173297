"""When Algorithm 1 runs LLE_Update (docs/design.md §4 "The update interval's unit").

Algorithm 1 runs LLE_Update when "training iteration mod lle_update_interval = 0", a training
iteration being one SAC update; its text also says "every lle_update_interval or B steps".
``unit`` makes the reading explicit:

* ``"updates"`` (the paper's reading, the default): count SAC minibatch updates. An LLE update
  runs right after SAC update number k * interval, also in the middle of a protocol cycle of
  many updates (the algorithm splits the cycle's learner call there).
* ``"env_steps"``: count environment steps; LLE updates run after the cycle's SAC updates.

Under the robosuite protocol (2,500 env steps, then 1,000 updates; interval 1,024) the two give
0.98 and 2.44 LLE updates per 1,000 SAC updates. The RLlib algorithm and the plain-torch
reference loop in ``benchmarks/`` share this class, so their schedules cannot drift apart.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Literal

IntervalUnit = Literal["updates", "env_steps"]
UNITS: tuple[str, ...] = ("updates", "env_steps")


@dataclass
class LLESchedule:
    """LLE_Update every ``interval`` ``unit``s, counted from ``last`` (the count at the
    previous LLE update, or where counting started).

    ``last`` starts at 0 for ``updates`` and at ``learning_starts`` for ``env_steps`` (no LLE
    update falls into the random warm-up); it is part of the checkpointed algorithm state.
    """

    interval: int
    unit: IntervalUnit = "updates"
    last: int = 0

    def __post_init__(self) -> None:
        if self.unit not in UNITS:
            raise ValueError(f"unknown LLE interval unit {self.unit!r}; allowed: {', '.join(UNITS)}")
        if self.interval < 1:
            raise ValueError(f"LLE update interval must be >= 1, got {self.interval}")

    def count(self, *, updates: int, env_steps: int) -> int:
        """The counter this schedule's unit reads."""
        return updates if self.unit == "updates" else env_steps

    def take_due(self, *, updates: int, env_steps: int) -> int:
        """How many LLE updates are due at these lifetime counts; marks them as done."""
        due = (self.count(updates=updates, env_steps=env_steps) - self.last) // self.interval
        if due > 0:
            self.last += due * self.interval
        return max(due, 0)

    def updates_until_due(self, updates: int) -> int | None:
        """SAC updates left until the next LLE update (>= 1), for the ``updates`` unit;
        None for ``env_steps`` (the cycle's env steps decide, not its updates)."""
        if self.unit != "updates":
            return None
        return max(self.last + self.interval - updates, 1)
