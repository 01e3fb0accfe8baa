"""The safety shield (formation/shield.py): it keeps safe actions, replaces the ones that
would collide, and fails loudly on bad input."""

import math

import pytest
import torch

from formation import EnvConfig, FormationEnv
from formation.evaluate import evaluate
from formation.shield import SafetyShield, check_shield_options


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


def test_env_action_controls_are_the_controls_a_step_applies():
    env = FormationEnv("paper-5", num_envs=3, obstacles=[], seed=0)
    td = env.reset()
    gen = torch.Generator().manual_seed(0)
    a_l = torch.rand(3, 1, 1, generator=gen) * 2 - 1
    a_f = torch.rand(3, 4, 2, generator=gen) * 2 - 1
    turn = torch.cat((a_l[..., 0], a_f[..., 0]), -1)
    accel = torch.cat((torch.zeros(3, 1), a_f[..., 1]), -1)
    # candidate dims broadcast: the same action twice along a trailing axis
    omega, acc = env.action_controls(turn[..., None].expand(-1, -1, 2), accel[..., None])
    td.set(("leader", "action"), a_l)
    td.set(("followers", "action"), a_f)
    speed = env.speed.clone()
    env.step(td)
    assert torch.equal(omega[..., 0], env.turn_rate) and torch.equal(omega[..., 1], env.turn_rate)
    expected = (speed + acc[..., 0] * env.config.dt).clamp(env.v_min, env.v_max)
    torch.testing.assert_close(env.speed, expected)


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
    shielded = SafetyShield(straight, env, groups=("leader", "followers"))
    assert first_collision(env, shielded, 12) == [-1]


def test_a_follower_meeting_another_vehicle_head_on_evades():
    env = FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0)
    shield = SafetyShield(straight, env, groups=("followers",))
    td = straight(env.reset())
    leader = td["leader", "position"][0, 0]
    # the first follower 25 m straight ahead of the leader, driving towards it at 10 m/s
    td["followers", "position"][0, 0] = leader + torch.tensor([0.0, 25.0])
    td["followers", "heading"][0, 0] = -math.pi / 2
    world = shield.sense(td)
    own = shield.clearance(world, torch.tensor([0]), torch.tensor([1]), *[torch.zeros(1, 1)] * 2)
    assert own.item() < 0  # straight on, the two would touch
    out = shield.filter(td)
    assert shield.last_override_count == 1
    action = out["followers", "action"][0, 0]
    assert not torch.equal(action, torch.zeros(2))
    kept = shield.clearance(world, torch.tensor([0]), torch.tensor([1]), *action.view(2, 1, 1))
    assert kept.item() >= shield.margin
    # the leader is not filtered here: it still drives straight on
    assert torch.equal(out["leader", "action"], torch.zeros(1, 1, 1))


def test_the_leaders_horizon_grows_as_its_turn_range_shrinks():
    """A disc's surface 70 m ahead: a leader that turns at 0.071 rad/s (recursive-27's 140 m
    radius; 17 steps, 85 m, to turn 0.6 rad) must start turning now, one that turns at
    pi/6 rad/s (3 steps) need not yet."""
    slow = EnvConfig(leader_turn_speed_fraction=1.0)  # (20 - 10 m/s) / R
    for formation, config, overridden in (
        ("recursive-27", slow, True),
        ("paper-3", EnvConfig(), False),
    ):
        start = FormationEnv(formation, num_envs=1, obstacles=[], config=config).starts[0]
        disc = [(float(start[0]), float(start[1]) + 80.0, 10.0)]  # the leader heads north
        env = FormationEnv(formation, num_envs=1, obstacles=disc, config=config, seed=0)
        shield = SafetyShield(straight, env, groups=("leader",))
        shield(straight(env.reset()))
        assert (shield.last_override_count == 1) is overridden, formation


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
        ({"groups": ("leaders",)}, "groups must be a non-empty subset"),
        ({"groups": ()}, "groups must be a non-empty subset"),
    ],
)
def test_bad_options_name_the_problem(options, message):
    with pytest.raises(ValueError, match=message):
        check_shield_options(**options)
    env = FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0)
    with pytest.raises(ValueError, match=message):
        SafetyShield(straight, env, **options)


def test_shield_needs_the_formation_env():
    with pytest.raises(TypeError, match="needs the FormationEnv"):
        SafetyShield(straight, object())


def test_evaluate_behind_the_shield_keeps_a_straight_driving_formation_off_the_discs():
    plain = evaluate(straight, "paper-3", num_layouts=8, policy_name="straight")
    shielded = evaluate(straight, "paper-3", num_layouts=8, shield={"margin": 2.0})
    assert shielded["policy"].endswith(" + shield")
    assert plain["end_rates"]["obstacle"] + plain["end_rates"]["route"] >= 0.25
    assert shielded["end_rates"]["obstacle"] + shielded["end_rates"]["route"] == 0.0
    # a short horizon does not see the map's edge in time to turn away from it head-on
    assert shielded["end_rates"]["out_of_map"] > 0
