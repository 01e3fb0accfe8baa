"""The safety shield (formation/control/shield.py): it keeps safe actions, replaces the ones that
would collide, and fails loudly on bad input."""

import math
from pathlib import Path

import pytest
import torch
import yaml

from formation import EnvConfig, FormationEnv
from formation.control.shield import SafetyShield, check_shield_options, shielded, speed_limits
from formation.evaluation.harness import evaluate

pytestmark = pytest.mark.usefixtures("one_thread")
ROOT = Path(__file__).resolve().parents[1]


def straight(td):
    """Every vehicle drives straight on at constant speed."""
    n = td["followers", "position"].shape[-2]
    td.set(("leader", "action"), torch.zeros(td.batch_size[0], 1, 1))
    td.set(("followers", "action"), torch.zeros(td.batch_size[0], n, 2))
    return td


def first_collision(env: FormationEnv, policy, steps: int) -> list[int]:
    """The step of each env's first collision (-1: none within ``steps``)."""
    td = env.reset()
    first = torch.full((env.num_envs,), -1)
    for t in range(steps):
        nxt = env.step(policy(td))["next"]
        ended = nxt["done"].view(-1) & (first < 0) & (nxt["event"].view(-1) > 1)
        first = torch.where(ended, t, first)
        td = nxt
    return first.tolist()


@pytest.mark.parametrize("overrides", [{}, {"leader_turn_speed_fraction": 1.0}])
def test_env_action_controls_are_the_controls_a_step_applies(overrides):
    """Each of 3 candidate actions along a trailing axis maps to what a step with that action
    applies (the formation-aware leader turn range included), within the speed limits that the
    shield predicts with."""
    gen = torch.Generator().manual_seed(0)
    a_l = torch.rand(2, 1, 1, 3, generator=gen) * 2.4 - 1.2  # some beyond [-1, 1]
    a_f = torch.rand(2, 8, 2, 3, generator=gen) * 2.4 - 1.2
    turn = torch.cat((a_l[..., 0, :], a_f[..., 0, :]), 1)  # (B, n, 3)
    accel = a_f[..., 1, :]  # (B, N, 3): the followers' only
    env = FormationEnv("paper-9", num_envs=2, obstacles=[], seed=0, **overrides)
    td = env.rand_step(env.reset())["next"]  # a non-zero last turn rate, for the ramp
    state = (env.position.clone(), env.heading.clone(), env.speed.clone(), env.turn_rate.clone())
    omega, acc = env.action_controls(turn, accel)
    v_min, v_max = speed_limits(env.config.vehicles, env.num_vehicles)
    assert omega.shape == acc.shape == (2, 9, 3)
    for k in range(3):
        env.position, env.heading, env.speed, env.turn_rate = (x.clone() for x in state)
        td.set(("leader", "action"), a_l[..., k].clamp(-1, 1))
        td.set(("followers", "action"), a_f[..., k].clamp(-1, 1))
        env.step(td)
        assert torch.equal(omega[..., k], env.turn_rate), k
        expected = (state[2] + acc[..., k] * env.config.world.dt).clamp(v_min, v_max)
        torch.testing.assert_close(env.speed, expected)
    assert torch.equal(acc[:, 0], torch.zeros(2, 3))  # the leader's speed is constant


def test_safe_actions_pass_unchanged():
    env = FormationEnv("paper-9", num_envs=2, obstacles=[], seed=0)
    shield = SafetyShield(straight, env)
    td = env.reset()
    before = straight(td.clone())
    after = shield(td)
    assert shield.last_override_count == 0
    assert torch.equal(after["followers", "action"], before["followers", "action"])
    assert torch.equal(after["leader", "action"], before["leader", "action"])


def test_a_leader_heading_into_a_disc_turns_away():
    disc = [(-200.0, -140.0, 10.0)]  # its surface 50 m ahead of the leader's start
    env = FormationEnv("paper-3", num_envs=1, obstacles=disc, seed=0)
    assert first_collision(env, straight, 12)[0] >= 0  # straight on, it hits the disc
    assert first_collision(env, SafetyShield(straight, env), 12) == [-1]


def test_a_follower_meeting_another_vehicle_head_on_evades():
    env = FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0)
    shield = SafetyShield(straight, env)
    td = straight(env.reset())
    leader = td["leader", "position"][0, 0]
    # the first follower 25 m straight ahead of the leader, driving towards it at 10 m/s
    td["followers", "position"][0, 0] = leader + torch.tensor([0.0, 25.0])
    td["followers", "heading"][0, 0] = -math.pi / 2
    world = shield.sense(td)
    own = shield.clearance(world, torch.tensor([0]), torch.tensor([1]), *[torch.zeros(1, 1)] * 2)
    assert own.item() < 0  # straight on, the two would touch
    out = shield.filter(td)
    assert shield.last_override_count == 2  # the follower and the leader it drives at
    action = out["followers", "action"][0, 0]
    assert not torch.equal(action, torch.zeros(2))
    kept = shield.clearance(world, torch.tensor([0]), torch.tensor([1]), *action.view(2, 1, 1))
    assert kept.item() >= shield.margin
    # the other follower, beside the leader and moving with it, keeps its action
    assert torch.equal(out["followers", "action"][0, 1], torch.zeros(2))


def test_the_leaders_horizon_grows_as_its_turn_range_shrinks():
    """A disc's surface 70 m ahead: a leader that turns at 0.071 rad/s (recursive-27's 140 m
    radius; 17 steps, 85 m, to turn 0.6 rad) must start turning now, one that turns at
    pi/6 rad/s (3 steps) need not yet."""
    slow = EnvConfig().replace(leader_turn_speed_fraction=1.0)  # (20 - 10 m/s) / R
    for formation, config, overridden in (
        ("recursive-27", slow, True),
        ("paper-3", EnvConfig(), False),
    ):
        start = FormationEnv(formation, num_envs=1, obstacles=[], config=config).starts[0]
        disc = [(float(start[0]), float(start[1]) + 80.0, 10.0)]  # the leader heads north
        env = FormationEnv(formation, num_envs=1, obstacles=disc, config=config, seed=0)
        turn = SafetyShield(straight, env)(straight(env.reset()))["leader", "action"]
        assert (turn.abs().item() > 0) is overridden, formation


def test_nan_actions_raise_instead_of_being_replaced():
    env = FormationEnv("paper-3", num_envs=2, obstacles=[], seed=0)

    def nan_policy(td):
        td = straight(td)
        td["followers", "action"][0, 1, 0] = float("nan")
        return td

    with pytest.raises(ValueError, match=r"\('followers', 'action'\) from the policy contains NaN"):
        SafetyShield(nan_policy, env)(env.reset())


@pytest.mark.parametrize(
    "options, message",
    [
        ({"horizon_steps": 0}, "horizon_steps must be an integer >= 1"),
        ({"horizon_steps": 2.5}, "horizon_steps must be an integer >= 1"),
        ({"leader_turn_angle": 0.0}, "leader_turn_angle must be a number > 0"),
        ({"margin": float("nan")}, "margin must be a finite number >= 0"),
        ({"turn_candidates": 1}, "turn_candidates must be an integer >= 2"),
    ],
)
def test_bad_options_name_the_problem(options, message):
    with pytest.raises(ValueError, match=message):
        check_shield_options(**options)
    env = FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0)
    with pytest.raises(ValueError, match=message):
        SafetyShield(straight, env, **options)


def test_an_option_of_another_name_is_refused_with_its_name():
    env = FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0)
    with pytest.raises(TypeError, match="horizon"):
        SafetyShield(straight, env, horizon=3)


def test_the_recipe_shields_with_the_shields_defaults():
    recipe = yaml.safe_load((ROOT / "recipes" / "ddpg_formation.yaml").read_text())["shield"]
    recipe.pop("report_rows")
    assert recipe == check_shield_options()
    shield = SafetyShield(straight, FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0))
    assert (shield.horizon_steps, shield.margin) == (recipe["horizon_steps"], recipe["margin"])


def test_shield_needs_the_formation_env():
    with pytest.raises(TypeError, match="needs the FormationEnv"):
        SafetyShield(straight, object())


def test_evaluate_behind_the_shield_keeps_a_straight_driving_formation_off_the_discs():
    short = {"world": {"max_steps": 80}}  # 40 s: 400 m straight on, about to leave the map
    plain = evaluate(straight, "paper-3", num_layouts=8, config=short, policy_name="straight")
    shielded = evaluate(straight, "paper-3", num_layouts=8, config=short, shield={"margin": 2.0})
    assert shielded["policy"].endswith(" + shield")
    assert plain["end_rates"]["obstacle"] + plain["end_rates"]["route"] >= 0.25
    assert shielded["end_rates"]["obstacle"] + shielded["end_rates"]["route"] == 0.0


def test_finished_envs_are_left_alone():
    disc = [(-200.0, -140.0, 10.0)]  # straight on, the leader would hit it within 5 s
    env = FormationEnv("paper-3", num_envs=2, obstacles=disc, seed=0)
    td = env.reset()
    for _ in range(7):  # drive straight on until the disc's surface is 15 m ahead
        td = env.step(straight(td))["next"]
    assert not td["done"].any()
    shield = SafetyShield(straight, env)
    assert not torch.equal(shield(td.clone())["leader", "action"], torch.zeros(2, 1, 1))
    assert shield.last_override_count == 2  # both leaders turn away
    # env 0 done: only env 1's leader is filtered; all done: nothing is, and nothing fails
    td.set("done", torch.tensor([[True], [False]]))
    out = shield(td.clone())
    assert shield.last_override_count == 1
    assert out["leader", "action"][0].item() == 0.0 and out["leader", "action"][1].item() != 0.0
    td.set("done", torch.ones(2, 1, dtype=torch.bool))
    shield(td.clone())
    assert shield.last_override_count == 0


def test_evaluate_refuses_a_shield_that_is_not_options():
    with pytest.raises(TypeError, match="shield must be None, True, False or a mapping"):
        evaluate(straight, "paper-3", num_layouts=1, shield="yes")


def test_shielded_wraps_only_when_asked():
    env = FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0)
    assert shielded(straight, env, None) is straight and shielded(straight, env, False) is straight
    assert shielded(straight, env, True).margin == 3.0
    assert shielded(straight, env, {"margin": 1.0}).margin == 1.0
