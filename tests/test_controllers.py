"""Tests of formation.control: the classical baseline (a TorchRL policy on FormationEnv) and
its free-heading search."""

from __future__ import annotations

import doctest
import math

import pytest
import torch

import formation.control.classical as controllers
import formation.control.free_heading as search
from formation.control.classical import ClassicalController
from formation.control.free_heading import free_heading
from formation.sim.env import FormationEnv
from formation.sim.events import Event
from formation.tree import Formation

SETTLE_STEPS = 40  # 20 s at dt = 0.5 s
COLLISIONS = (Event.OBSTACLE, Event.ROUTE, Event.VEHICLE, Event.OUT_OF_MAP)


pytestmark = pytest.mark.usefixtures("one_thread")


def run_first_episodes(env: FormationEnv, policy, max_steps: int | None = None) -> dict:
    """Runs every env until its first episode ends (or ``max_steps``).

    Returns:
        ``event`` ``(B,)`` the root event that ended each first episode (0: still running),
        ``steps`` ``(B,)`` its length, ``error`` ``(T, B, N)`` slot error / slot distance after
        every step (NaN once the env's first episode is over), ``events`` ``(T, B)`` the root
        event after every step (0 once over).
    """
    max_steps = env.config.world.max_steps if max_steps is None else max_steps
    b = env.num_envs
    td = env.reset()
    over = torch.zeros(b, dtype=torch.bool)
    event = torch.zeros(b, dtype=torch.long)
    steps = torch.zeros(b, dtype=torch.long)
    errors, events = [], []
    for t in range(max_steps):
        td = policy(td)
        td, td_next = env.step_and_maybe_reset(td)
        ev = td["next", "event"][:, 0]
        frac = td["next", "followers", "slot_error"][..., 0] / env.slot_distance
        errors.append(torch.where(over.unsqueeze(-1), torch.nan, frac))
        events.append(torch.where(over, 0, ev))
        ended = ~over & (ev != Event.NONE)
        event = torch.where(ended, ev, event)
        steps = torch.where(ended, t + 1, steps)
        over |= ended
        td = td_next
        if bool(over.all()):
            break
    return {
        "event": event,
        "steps": steps,
        "error": torch.stack(errors),
        "events": torch.stack(events),
    }


# ---------------------------------------------------------------------------- the module
def test_is_a_policy_with_documented_keys_and_bounded_actions():
    env = FormationEnv("paper-9", num_envs=5, obstacles=None, seed=3)
    policy = ClassicalController(env)
    assert ("leader", "action") in policy.out_keys and ("followers", "action") in policy.out_keys
    td = env.reset()
    assert all(key in td.keys(True) for key in policy.in_keys)
    out = policy(td.clone())
    assert out["leader", "action"].shape == (5, 1, 1)
    assert out["followers", "action"].shape == (5, 8, 2)
    for key in policy.out_keys:
        assert torch.isfinite(out[key]).all()
        assert out[key].abs().max() <= 1.0
    # No state: the same input gives the same output.
    again = policy(td.clone())
    for key in policy.out_keys:
        assert torch.equal(out[key], again[key])


def test_env_rollout_with_auto_reset():
    env = FormationEnv("paper-3", num_envs=3, obstacles=None, seed=1, max_steps=30)
    policy = ClassicalController(env)
    td = env.rollout(70, policy, break_when_any_done=False)
    assert td.batch_size == (3, 70)
    assert td["followers", "action"].abs().max() <= 1.0
    assert bool(td["next", "done"].any())  # the time limit reset every env at least once


def test_obstacle_map_is_read_from_the_env_at_every_call():
    env = FormationEnv("paper-3", num_envs=2, obstacles=[], seed=0)
    policy = ClassicalController(env)
    td = env.reset()
    free = policy(td.clone())["followers", "action"]
    assert torch.equal(free, policy(td.clone())["followers", "action"])
    ahead = env.position[:, 1] + torch.tensor([0.0, 12.0])  # the vehicles head north
    env.obstacles = torch.cat((ahead, torch.full((2, 1), 5.0)), -1).unsqueeze(1)  # (B, 1, 3)
    blocked = policy(td.clone())["followers", "action"]
    assert (blocked[:, 0, 0] - free[:, 0, 0]).abs().min() > 0.1  # the first follower turns away


def test_observation_carries_the_parent_turn_rate_the_controller_reads():
    env = FormationEnv("paper-5", num_envs=2, obstacles=[], seed=0)
    td = env.reset()
    td["leader", "action"] = torch.full((2, 1, 1), 0.5)
    td["followers", "action"] = torch.full((2, 4, 2), -0.25)
    nxt = env.step(td)["next"]
    frac = nxt["followers", "observation"][..., controllers.PARENT_TURN_INDEX]
    expected = torch.where(env.parent_index == 0, 0.5, -0.25).expand(2, -1)
    assert torch.allclose(frac, expected)


def test_clearance_accounts_for_half_width_and_turns_follow_the_radius():
    env = FormationEnv("paper-9", num_envs=1, obstacles=[])
    cfg = env.config
    wide = ClassicalController(env)
    half = env.formation.half_width()
    levels = wide.leader.inflation
    assert levels[0].item() == pytest.approx(half + cfg.vehicles.vehicle_radius + 6.0)
    assert levels[-1].item() == pytest.approx(cfg.vehicles.vehicle_radius + 3.0)
    assert bool((levels[1:] < levels[:-1]).all())  # the preferred (widest) first
    # A wider formation turns more gently, and never beyond the env's limit.
    small = ClassicalController(FormationEnv("paper-3", num_envs=1, obstacles=[]))
    assert small.leader.turn_limit > wide.leader.turn_limit
    assert wide.leader.turn_limit <= cfg.vehicles.leader_max_turn_rate
    assert small.leader.turn_accel > wide.leader.turn_accel


def test_free_heading_goes_around_a_disc_and_keeps_a_free_bearing():
    position = torch.zeros(1, 1, 2)
    east = torch.zeros(1, 1)
    speed = torch.full((1, 1), 10.0)
    kw = dict(
        speed=speed,
        inflation=torch.tensor([5.0]),
        reach=torch.full((1, 1), 100.0),
        turn_rate=torch.tensor([0.5]),
        turn_accel=torch.tensor([1.0]),
    )
    ahead = torch.tensor([[[40.0, 0.0, 10.0]]])
    chosen, level, dyn = free_heading(position, east, east, obstacles=ahead, **kw)
    assert abs(chosen.item()) >= math.asin(15.0 / 40.0)  # clears the inflated disc
    assert level.item() == 0 and dyn.item() == 0
    aside = torch.tensor([[[40.0, 60.0, 10.0]]])
    chosen, _, _ = free_heading(position, east, east, obstacles=aside, **kw)
    assert chosen.item() == pytest.approx(0.0)
    inactive = torch.tensor([[[1.0e6, 1.0e6, 0.0]]])
    chosen, _, _ = free_heading(position, east, east, obstacles=inactive, **kw)
    assert chosen.item() == pytest.approx(0.0)


def _random_search(seed: int, b: int = 64, k: int = 3, m: int = 24):
    """``(position, free_heading keywords, generator)`` of ``b`` envs of ``k`` vehicles among
    ``m`` random discs on a 500 m map, two levels and two dynamics."""
    g = torch.Generator().manual_seed(seed)
    position = (torch.rand(b, k, 2, generator=g) - 0.5) * 400.0
    obstacles = torch.cat(
        (
            (torch.rand(b, m, 2, generator=g) - 0.5) * 500.0,
            torch.rand(b, m, 1, generator=g) * 25.0,
        ),
        dim=-1,
    )
    speed = 2.0 + torch.rand(b, k, generator=g) * 10.0
    kw = dict(
        desired=(torch.rand(b, k, generator=g) - 0.5) * 2 * math.pi,
        heading=(torch.rand(b, k, generator=g) - 0.5) * 2 * math.pi,
        speed=speed,
        obstacles=obstacles,
        inflation=torch.tensor([20.0, 6.5]),
        reach=speed * 5.0 + 6.5,
        turn_rate=torch.tensor([0.3, 1.0]),
        turn_accel=torch.tensor([0.5, 10.0]),
        bound=250.0,
        level_cost=0.3,
        dynamics_cost=1.5,
    )
    return position, kw, g


def test_free_heading_skips_only_the_discs_no_path_can_reach(monkeypatch):
    """The search drops the discs beyond every path's reach before the distance tests: the
    same headings, levels and dynamics as with every disc tested."""
    m = 24
    position, kw, _ = _random_search(3, m=m)
    kw["obstacles"][:, ::5, 2] = 0.0  # some inactive discs
    pruned = free_heading(position, **kw)
    kept = []
    real = search._reachable_discs

    def every_disc(centre, big, dist, active, path_length):
        kept.append(real(centre, big, dist, active, path_length)[0].shape[1])
        return centre, big, dist, active

    monkeypatch.setattr(search, "_reachable_discs", every_disc)
    every = free_heading(position, **kw)
    assert 0 < kept[0] < m  # the test exercises a real cut
    for p, e in zip(pruned, every, strict=True):
        assert torch.equal(p, e)
    # blocked candidates exist: the choice is not simply the desired heading everywhere
    assert not torch.allclose(pruned[0], search.wrap_angle(kw["desired"]))


def test_free_heading_searches_only_where_the_desired_heading_is_blocked(monkeypatch):
    """A vehicle whose desired heading is free at the first level and dynamics keeps it
    without the search: the same headings, levels and dynamics as searching every vehicle."""
    b, k = 64, 3
    position, kw, g = _random_search(5, b=b, k=k)
    kw.update(turn_now=torch.randn(b, k, generator=g) * 0.2, target=torch.tensor([100.0, 100.0]))
    searched = []
    real = search._desired_blocked

    def record(*args):
        searched.append(real(*args))
        return searched[-1]

    monkeypatch.setattr(search, "_desired_blocked", record)
    skipped = free_heading(position, **kw)
    assert 0 < int(searched[0].sum()) < b * k  # some vehicles are searched, some are not
    monkeypatch.setattr(search, "_desired_blocked", lambda *a: torch.ones(b, k, dtype=bool))
    every = free_heading(position, **kw)
    for x, y in zip(skipped, every, strict=True):
        assert torch.equal(x, y)
    # the skipped ones keep their desired heading, at the first level and dynamics
    kept = ~searched[0]
    assert torch.equal(skipped[0][kept], search.wrap_angle(kw["desired"])[kept])
    assert not skipped[1][kept].any() and not skipped[2][kept].any()


def test_docstring_examples():
    result = doctest.testmod(controllers, optionflags=doctest.ELLIPSIS)
    assert result.attempted > 0 and result.failed == 0


# ---------------------------------------------------------------------------- free space
@pytest.mark.parametrize("name", ["paper-3", "paper-5", "paper-9"])
def test_free_space_holds_the_formation_and_reaches_the_target(name):
    env = FormationEnv(name, num_envs=2, obstacles=[], seed=0, validate_actions=False)
    result = run_first_episodes(env, ClassicalController(env))
    assert (result["event"] == Event.GOAL).all(), result["event"]
    hit = torch.zeros_like(result["events"], dtype=torch.bool)
    for code in COLLISIONS:
        hit |= result["events"] == code
    assert not hit.any()
    settled = result["error"][SETTLE_STEPS - 1 :]  # from 20 s until the episode ends
    assert int(result["steps"].min()) > SETTLE_STEPS
    worst = float(settled.nan_to_num(0.0).max())
    assert worst <= 0.10, f"{name}: slot error reached {worst:.3f} of the slot distance"


# ---------------------------------------------------------------------------- evaluation bank
def bank_success(form, num_layouts: int) -> tuple[float, float]:
    """Success rate and mean settled slot error / distance over the first ``num_layouts``
    layouts of the evaluation bank."""
    env = FormationEnv(form, num_envs=num_layouts, obstacles="bank", seed=0, validate_actions=False)
    result = run_first_episodes(env, ClassicalController(env))
    success = float((result["event"] == Event.GOAL).float().mean())
    settled = result["error"][SETTLE_STEPS - 1 :]
    return success, float(settled.nanmean())


@pytest.mark.parametrize(
    ("form", "num_layouts", "floor"),
    [
        # each floor lies about 10 points below the controller's success on those layouts
        ("paper-3", 40, 0.9),
        ("paper-9", 40, 0.85),
        pytest.param("paper-5", 100, 0.9, marks=pytest.mark.slow),
        pytest.param("recursive-27", 100, 0.7, marks=pytest.mark.slow),
    ],
)
def test_bank_success_rate(form, num_layouts, floor):
    success, error = bank_success(Formation.preset(form), num_layouts)
    assert success >= floor, f"{form}: success {success:.2f} < {floor}"
    assert error < 0.2, f"{form}: mean settled slot error {error:.3f} of the slot distance"
