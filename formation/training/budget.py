"""A run's wall-clock budget that leaves room for the report after training.

The recipe's report (the bank evaluation of the trained policy, the classical controller's rows,
the renders) runs after training, and on a slow machine it takes minutes. :class:`RunBudget`
decides after each training iteration whether another one still fits: the run so far, one more
iteration (and the validation it brings, if any), and the report's remaining cost must stay
within the budget. The report's cost is not guessed from constants: the caller measures a part of
it before training (the recipe: the classical controller's rows, computed first) and reserves
that much for the rest, scaled by how much slower the machine has become since (the median of the
last iterations' durations over that of the first ones).
"""

from __future__ import annotations

import statistics
import time
from collections.abc import Callable

__all__ = ["RunBudget"]


class RunBudget:
    """When a run with a wall-clock budget stops training.

    Args:
        budget_s: seconds the whole run may take (0: no limit), s.
        spent_s: seconds of this run spent before this process started (a resumed run's earlier
            training time), s.
        window: how many iterations the speed is measured over, at the start and at the end.
        clock: seconds, monotonic (a test's fake clock).
        started: the ``clock``'s reading when this process's part of the run began (default:
            at construction).

    All times are wall-clock seconds of this process's ``clock``.
    """

    def __init__(
        self,
        budget_s: float,
        spent_s: float = 0.0,
        window: int = 20,
        clock: Callable[[], float] = time.perf_counter,
        started: float | None = None,
    ) -> None:
        if budget_s < 0:
            raise ValueError(f"budget_s must be >= 0 (0: no limit), got {budget_s}")
        if spent_s < 0:
            raise ValueError(f"spent_s must be >= 0, got {spent_s}")
        if window < 1:
            raise ValueError(f"window must be >= 1, got {window}")
        self.budget_s = float(budget_s)
        self.spent_s = float(spent_s)
        self.window = window
        self._clock = clock
        self._started = clock() if started is None else float(started)
        self.reserve_s = 0.0  # the report's measured part, s (reserve())
        self._first: list[float] = []  # the first `window` iteration durations, s
        self._last: list[float] = []  # the latest `window`, s

    def elapsed_s(self) -> float:
        """The run's seconds so far: :attr:`spent_s` plus this process's since ``started``."""
        return self.spent_s + self._clock() - self._started

    def reserve(self, seconds: float) -> None:
        """Keeps ``seconds`` (the report's measured part, at this moment's speed) for the report;
        repeated calls add up."""
        if seconds < 0:
            raise ValueError(f"a reserve must be >= 0 s, got {seconds}")
        self.reserve_s += float(seconds)

    def iteration(self, seconds: float) -> None:
        """Records one training iteration's duration (collection and updates; the caller leaves
        out iterations whose cost differs, such as those before the gradient steps begin), s."""
        if len(self._first) < self.window:
            self._first.append(float(seconds))
        self._last = [*self._last, float(seconds)][-self.window :]

    def slowdown(self) -> float:
        """How many times slower the latest iterations ran than the first ones (at least 1: a
        machine that speeds up keeps the reserve as measured)."""
        if not self._first:
            return 1.0
        return max(1.0, statistics.median(self._last) / statistics.median(self._first))

    def report_reserve_s(self) -> float:
        """The seconds kept for the report now: the reserve times :meth:`slowdown`."""
        return self.reserve_s * self.slowdown()

    def exhausted(self, next_extra_s: float = 0.0) -> bool:
        """Whether training stops now: the run so far, one more iteration (the median of the
        latest), ``next_extra_s`` and :meth:`report_reserve_s` would exceed the budget.

        Args:
            next_extra_s: seconds the next iteration adds beyond an iteration's usual cost (a
                validation it will run), s.
        """
        if not self.budget_s:
            return False
        next_iteration = statistics.median(self._last) if self._last else 0.0
        planned = self.elapsed_s() + next_iteration + next_extra_s + self.report_reserve_s()
        return planned > self.budget_s

    def summary(self) -> dict:
        """The budget's figures for ``timing.json``, s."""
        return {
            "budget_s": self.budget_s,
            "report_reserve_measured_s": self.reserve_s,
            "slowdown": self.slowdown(),
            "report_reserve_s": self.report_reserve_s(),
        }
