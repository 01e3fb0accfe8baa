"""formation.training.budget.RunBudget, on a fake clock."""

import pytest

from formation.training.budget import RunBudget


class Clock:
    def __init__(self) -> None:
        self.now = 100.0

    def __call__(self) -> float:
        return self.now


def test_no_budget_never_stops():
    clock = Clock()
    budget = RunBudget(0.0, clock=clock)
    budget.reserve(1e6)
    clock.now += 1e9
    assert not budget.exhausted()


def test_the_report_reserve_and_the_next_iteration_are_kept():
    clock = Clock()
    budget = RunBudget(100.0, clock=clock)
    clock.now += 10.0  # setup
    budget.reserve(20.0)  # the classical rows took 20 s
    for _ in range(3):
        clock.now += 2.0
        budget.iteration(2.0)
    # 16 s so far + 2 s of a next iteration + 20 s of report = 38 s: go on
    assert budget.elapsed_s() == pytest.approx(16.0)
    assert not budget.exhausted()
    clock.now += 61.0  # 77 s so far: 77 + 2 + 20 = 99 <= 100
    assert not budget.exhausted()
    assert budget.exhausted(next_extra_s=1.5)  # a validation next: 100.5
    clock.now += 1.5
    assert budget.exhausted()


def test_a_slower_machine_keeps_a_larger_reserve():
    clock = Clock()
    budget = RunBudget(1000.0, window=3, clock=clock)
    budget.reserve(10.0)
    for seconds in (1.0, 1.0, 1.0, 3.0, 3.0, 3.0):
        budget.iteration(seconds)
    assert budget.slowdown() == pytest.approx(3.0)
    assert budget.report_reserve_s() == pytest.approx(30.0)
    for seconds in (0.5, 0.5, 0.5):  # faster than at the start: the reserve as measured
        budget.iteration(seconds)
    assert budget.slowdown() == 1.0
    assert budget.report_reserve_s() == pytest.approx(10.0)


def test_a_few_slow_iterations_do_not_inflate_the_reserve():
    budget = RunBudget(1000.0, clock=Clock())  # the default window: 20 iterations
    budget.reserve(10.0)
    for seconds in [3.0] * 30 + [20.0] * 3:  # a transient, as two runs sharing 2 cores showed
        budget.iteration(seconds)
    assert budget.slowdown() == 1.0
    for seconds in [9.0] * 11:  # a lasting slowdown: most of the window
        budget.iteration(seconds)
    assert budget.slowdown() == pytest.approx(3.0)


def test_a_resumed_run_counts_its_earlier_time():
    clock = Clock()
    budget = RunBudget(100.0, spent_s=90.0, clock=clock, started=clock.now - 5.0)
    assert budget.elapsed_s() == pytest.approx(95.0)
    budget.reserve(6.0)
    assert budget.exhausted()
    assert budget.summary() == {
        "budget_s": 100.0,
        "report_reserve_measured_s": 6.0,
        "slowdown": 1.0,
        "report_reserve_s": 6.0,
    }


@pytest.mark.parametrize(
    "kwargs, message",
    [
        ({"budget_s": -1.0}, "budget_s must be >= 0"),
        ({"budget_s": 1.0, "spent_s": -1.0}, "spent_s must be >= 0"),
        ({"budget_s": 1.0, "window": 0}, "window must be >= 1"),
    ],
)
def test_bad_arguments_are_named(kwargs, message):
    with pytest.raises(ValueError, match=message):
        RunBudget(**kwargs)


def test_a_negative_reserve_is_refused():
    with pytest.raises(ValueError, match="a reserve must be >= 0"):
        RunBudget(10.0).reserve(-1.0)
