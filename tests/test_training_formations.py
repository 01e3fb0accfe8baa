"""Training-only randomisation (formations, starts, the leader's width, follower-only obstacles)
and the leader's reward terms."""

import math

import pytest
import torch

from formation import FormationEnv
from formation.config import EnvConfig
from formation.sim.dynamics import leader_turn_range
from formation.sim.formations import level_offsets

RANDOM = dict(formation_scale_min=0.6, formation_scale_max=1.5, bearing_jitter=0.3)


def _offsets(env):
    """Every vehicle's offset from the leader in each env's current formation, north, m."""
    heading = env.config.vehicles.initial_heading
    return level_offsets(
        env._slot_distance, env._slot_bearing, env.parent_index, env.formation.depth, heading
    )


def test_each_episode_draws_a_scaled_and_jittered_formation():
    env = FormationEnv("paper-9", num_envs=64, seed=0, **RANDOM)
    td = env.reset()
    scale = env._slot_distance / env.slot_distance  # (B, N)
    assert torch.allclose(scale, scale[:, :1].expand_as(scale))  # one scale per env
    assert float(scale.min()) >= 0.6 and float(scale.max()) <= 1.5
    assert float(scale.std()) > 0.1
    jitter = env._slot_bearing - env.slot_bearing
    assert float(jitter.abs().max()) <= 0.3 + 1e-6 and float(jitter.abs().max()) > 0.2
    # the vehicles start in the drawn formation, shrunk: every slot error is d (1 - 1/sqrt 2)
    expected = env._slot_distance * (1 - 1 / math.sqrt(2))
    torch.testing.assert_close(td["followers", "slot_error"][..., 0], expected, atol=1e-4, rtol=0)
    # no two drawn slots closer than the formation's min_separation, everyone inside the map
    offsets = _offsets(env)
    gap = torch.cdist(offsets, offsets) + torch.eye(env.num_vehicles) * 1e9
    assert float(gap.min()) >= env.formation.min_separation
    assert (
        float(env.position.abs().max())
        < env.config.world.map_half_size - env.config.world.start_margin
    )
    # the leader sees the half-width of its own episode's formation
    lateral = offsets[..., 0].abs().amax(-1)
    torch.testing.assert_close(env._half_width, lateral)


def test_partial_reset_redraws_only_the_reset_envs_and_seed_repeats():
    env = FormationEnv("paper-5", num_envs=8, seed=3, **RANDOM)
    td = env.reset()
    before = env._slot_distance.clone()
    mask = torch.zeros(8, 1, dtype=torch.bool)
    mask[2] = True
    td["_reset"] = mask
    env.reset(td)
    changed = (env._slot_distance != before).any(-1)
    assert changed.tolist() == [i == 2 for i in range(8)]
    again = FormationEnv("paper-5", num_envs=8, seed=3, **RANDOM)
    again.reset()
    torch.testing.assert_close(again._slot_distance, before, rtol=0, atol=0)


def test_default_config_keeps_the_formation_and_evaluation_turns_randomisation_off():
    env = FormationEnv("paper-9", num_envs=4, seed=0)
    env.reset()
    assert torch.equal(env._slot_distance, env.slot_distance.expand(4, -1))
    cfg = EnvConfig().replace(**RANDOM)
    assert (
        cfg.randomization.draws_formations and not cfg.evaluation().randomization.draws_formations
    )
    assert cfg.evaluation().replace(**RANDOM) == cfg


def test_start_jitter_moves_each_follower_within_its_disc_and_never_crowds():
    plain = FormationEnv("paper-9", num_envs=256, seed=5, **RANDOM)
    plain.reset()
    env = FormationEnv("paper-9", num_envs=256, seed=5, start_jitter=0.5, **RANDOM)
    td = env.reset()
    # the same formations are drawn, and the followers' starts move relative to the leader's
    # (which the wider envelope may move inward, once for all envs)
    torch.testing.assert_close(env._slot_distance, plain._slot_distance, rtol=0, atol=0)
    shift = (env.position - env.position[:, :1]) - (plain.position - plain.position[:, :1])
    moved = shift[:, 1:].norm(dim=-1)
    assert float((moved / env._slot_distance).max()) <= 0.5 + 1e-5
    assert float((moved / env._slot_distance).mean()) > 0.2
    # some followers now start behind their slot (none does without the jitter)
    forward = td["followers", "observation"][..., 0]
    assert float((forward > 0).float().mean()) > 0.1
    assert not bool((plain.reset()["followers", "observation"][..., 0] > 0).any())
    gap = torch.cdist(env.position, env.position) + torch.eye(env.num_vehicles) * 1e9
    unmoved = torch.cdist(plain.position, plain.position) + torch.eye(env.num_vehicles) * 1e9
    floor = unmoved.amin((-1, -2)).clamp_max(env.formation.min_separation)
    assert bool((gap.amin((-1, -2)) >= floor).all())
    assert (
        float(env.position.abs().max())
        < env.config.world.map_half_size - env.config.world.start_margin
    )
    again = FormationEnv("paper-9", num_envs=256, seed=5, start_jitter=0.5, **RANDOM)
    again.reset()
    torch.testing.assert_close(again.position, env.position, rtol=0, atol=0)
    cfg = EnvConfig().replace(start_jitter=0.5)
    assert cfg.randomization.draws_formations and cfg.evaluation().randomization.start_jitter == 0.0
    with pytest.raises(ValueError, match="start_jitter"):
        EnvConfig().replace(start_jitter=1.5)


def test_randomised_formations_need_random_layouts():
    with pytest.raises(ValueError, match="random obstacle layouts"):
        FormationEnv("paper-3", num_envs=2, obstacles="bank", **RANDOM)
    with pytest.raises(ValueError, match="formation_scale_min"):
        EnvConfig().replace(formation_scale_min=2.0, formation_scale_max=1.0)
    with pytest.raises(ValueError, match="bearing_jitter"):
        EnvConfig().replace(bearing_jitter=-0.1)


def test_leader_clearance_term():
    # heading north from (0, -200); a disc 20 m to the leader's right: surface 15 m away
    cfg = dict(leader_clearance_weight=0.5, leader_start=(0.0, -200.0))
    env = FormationEnv("paper-3", num_envs=1, obstacles=[(20.0, -195.0, 5.0)], seed=0, **cfg)
    td = env.reset()
    td["leader", "action"] = torch.zeros(1, 1, 1)
    td["followers", "action"] = torch.zeros(1, 2, 2)
    out = env.step(td)["next"]
    clearance = env.formation.half_width() + 1.0 + 6.0
    surface = math.hypot(20.0, 5.0 - 5.0) - 5.0  # the leader moved 5 m north
    expected = -0.5 * (1 - surface / clearance)
    assert float(out["leader", "reward_terms", "clearance"]) == pytest.approx(expected, abs=1e-4)
    free = FormationEnv(
        "paper-3", num_envs=1, obstacles=[(20.0, -195.0, 5.0)], seed=0, leader_start=(0.0, -200.0)
    )
    td = free.reset()
    td["leader", "action"] = torch.zeros(1, 1, 1)
    td["followers", "action"] = torch.zeros(1, 2, 2)
    assert float(free.step(td)["next", "leader", "reward_terms", "clearance"]) == 0.0


@pytest.mark.parametrize(
    "preset, radius",
    [("paper-3", 20.0), ("paper-9", math.hypot(42.43, 42.43)), ("recursive-27", 140.0)],
)
def test_formation_aware_leader_turn_range(preset, radius):
    env = FormationEnv(
        preset,
        num_envs=2,
        obstacles=[],
        seed=0,
        leader_turn_speed_fraction=0.8,
        leader_sees_turn_range=True,
    )
    cfg = env.config
    expected = min(
        max((0.8 * 20.0 - 10.0) / radius, cfg.vehicles.leader_min_turn_range), math.pi / 6
    )
    td = env.reset()
    seen = td["leader", "observation"][:, 0, -1]
    assert torch.allclose(
        seen, torch.full((2,), expected / cfg.vehicles.leader_max_turn_rate), atol=1e-4
    )
    td["leader", "action"] = torch.tensor([[[1.0]], [[-0.5]]])
    td["followers", "action"] = torch.zeros(2, env.num_followers, 2)
    env.step(td)
    assert torch.allclose(env.turn_rate[:, 0], torch.tensor([expected, -0.5 * expected]), atol=1e-5)
    # the followers keep their full range; so does the leader with the option off
    assert torch.allclose(env.turn_rate[:, 1:], torch.zeros(2, env.num_followers))
    plain = FormationEnv(preset, num_envs=1, obstacles=[], seed=0)
    td = plain.reset()
    td["leader", "action"] = torch.ones(1, 1, 1)
    td["followers", "action"] = torch.zeros(1, plain.num_followers, 2)
    plain.step(td)
    assert float(plain.turn_rate[0, 0]) == pytest.approx(math.pi / 6)


def test_turn_range_follows_each_randomised_formation():
    env = FormationEnv("paper-3", num_envs=64, seed=3, leader_turn_speed_fraction=1.0, **RANDOM)
    env.reset()
    expected = ((20.0 - 10.0) / env._radius).clamp(0.05, math.pi / 6)
    assert torch.allclose(env._turn_range[:, 0], expected)
    assert env._turn_range[:, 0].unique().numel() > 10  # radii differ per env


def test_turn_range_fraction_must_leave_a_speed_margin():
    with pytest.raises(ValueError, match="leader_turn_speed_fraction"):
        EnvConfig().replace(
            leader_turn_speed_fraction=0.5
        )  # 0.5 * 20 m/s is the leader's own speed
    with pytest.raises(ValueError, match="leader_min_turn_range"):
        EnvConfig().replace(leader_min_turn_range=0.0)


def test_classical_leader_drives_the_same_with_and_without_the_turn_range():
    from formation.control.classical import ClassicalController

    paths = []
    for fraction in (0.0, 1.0):
        env = FormationEnv(
            "paper-9", num_envs=1, obstacles=[], seed=0, leader_turn_speed_fraction=fraction
        )
        controller = ClassicalController(env)
        td = env.reset()
        turns = []
        for _ in range(30):
            td = env.step(controller(td))["next"]
            turns.append(env.turn_rate[0, 0].clone())
        paths.append(torch.stack(turns))
    # its commands (its own soft limit, 0.1 rad/s here) lie inside both ranges; it does turn
    assert paths[0].abs().max() > 0.05
    assert torch.allclose(paths[0], paths[1], atol=1e-5)


def test_full_leader_steering_turns_only_the_steering_limits_off():
    cfg = EnvConfig().replace(leader_turn_speed_fraction=1.0, leader_sees_turn_rate=True)
    plain = cfg.full_leader_steering()
    assert plain.vehicles.leader_turn_speed_fraction == 0.0
    # observations keep their size: a checkpoint's policy would still load on it
    assert plain.sensing.leader_sees_turn_rate


def test_leader_turn_change_term():
    env = FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0, leader_turn_change_weight=0.5)
    td = env.reset()
    values = []
    for command in (1.0, 1.0, -1.0):
        td["leader", "action"] = torch.full((1, 1, 1), command)
        td["followers", "action"] = torch.zeros(1, 2, 2)
        td = env.step(td)["next"]
        values.append(float(td["leader", "reward_terms", "turn_change"]))
    # 0 -> full turn: half the range; a steady turn: nothing; full left -> full right: all of it
    assert values == pytest.approx([-0.5 * 0.25, 0.0, -0.5], abs=1e-6)


def _reversal_penalty(obstacles, formation="paper-3", **overrides):
    """The leader's turn_change term when it steers full left, then full right."""
    env = FormationEnv(formation, num_envs=1, obstacles=obstacles, seed=0, **overrides)
    td = env.reset()
    for command in (1.0, -1.0):
        td["leader", "action"] = torch.full((1, 1, 1), command)
        td["followers", "action"] = torch.zeros(1, env.num_followers, 2)
        td = env.step(td)["next"]
    return float(td["leader", "reward_terms", "turn_change"]), env


def test_leader_turn_change_fades_near_obstacles():
    weights = dict(leader_turn_change_weight=0.5, leader_turn_change_free_distance=40.0)
    open_space, _ = _reversal_penalty([], **weights)
    assert open_space == pytest.approx(-0.5, abs=1e-6)  # nothing sensed: the full weight
    close, _ = _reversal_penalty([(-200.0, -170.0, 8.0)], **weights)
    assert close == 0.0  # inside the formation's clearance: turning is free
    mid, env = _reversal_penalty([(-200.0, -145.0, 8.0)], **weights)
    surface = torch.linalg.vector_norm(torch.tensor([-200.0, -145.0]) - env.position[0, 0]) - 8.0
    clearance = (
        env._half_width[0]
        + env.config.vehicles.vehicle_radius
        + env.config.rewards.leader_clearance_margin
    )
    expected = -0.5 * float(((surface - clearance) / 40.0).clamp(0.0, 1.0))
    assert -0.5 < mid < 0.0
    assert mid == pytest.approx(expected, abs=1e-5)


def _one_disc_env(index: int, disc: tuple[float, float, float]) -> FormationEnv:
    """paper-3, one follower-only disc per layout, every disc inactive but ``index``."""
    from formation.sim.layouts import INACTIVE

    env = FormationEnv("paper-3", num_envs=1, seed=0, follower_only_obstacles=1)
    env.reset()
    env.obstacles[..., :2] = INACTIVE
    env.obstacles[..., 2] = 0.0
    env.obstacles[0, index] = torch.tensor(disc)
    return env


def _zero_step(env: FormationEnv):
    """The next state after one step with zero actions, from the current (just reset) state."""
    zeros = torch.zeros(1, env.num_vehicles, dtype=torch.int64)
    td = env._observe(zeros, zeros[:, 0], terms=None)  # env.reset() would draw a new layout
    td["leader", "action"] = torch.zeros(1, 1, 1)
    td["followers", "action"] = torch.zeros(1, 2, 2)
    return env.step(td)["next"]


def test_follower_only_obstacles_reach_the_followers_and_never_the_leader():
    from formation.sim.events import Event
    from formation.sim.layouts import INACTIVE

    env = FormationEnv("paper-3", num_envs=100, seed=0, follower_only_obstacles=3)
    env.reset()
    assert env.obstacles.shape[1] == 8 + 3
    assert int((env.obstacles[:, 8:, 0] < INACTIVE).sum(-1).min()) >= 1
    # the banks (and so evaluation and validation) never have them
    bank = FormationEnv("paper-3", num_envs=2, obstacles="bank", follower_only_obstacles=3)
    assert bank.obstacles.shape[1] == 8 and bank._leader_blind is None
    assert (
        EnvConfig()
        .replace(follower_only_obstacles=3)
        .evaluation()
        .randomization.follower_only_obstacles
        == 0
    )
    with pytest.raises(ValueError, match="follower_only_obstacles"):
        EnvConfig().replace(follower_only_obstacles=-1)

    leader = _one_disc_env(0, (0.0, 0.0, 0.0)).position[0, 0]
    follower = _one_disc_env(0, (0.0, 0.0, 0.0)).position[0, 1]
    ahead = (float(leader[0]), float(leader[1]) + 40.0, 15.0)
    empty = _zero_step(_one_disc_env(0, (INACTIVE, INACTIVE, 0.0)))
    blind = _zero_step(_one_disc_env(8, ahead))  # the last disc: follower-only
    seen = _zero_step(_one_disc_env(0, ahead))  # a regular disc at the same place
    assert torch.equal(blind["leader", "observation"], empty["leader", "observation"])
    assert torch.equal(blind["leader", "reward"], empty["leader", "reward"])
    assert not torch.equal(seen["leader", "observation"], empty["leader", "observation"])
    assert torch.equal(blind["followers", "observation"], seen["followers", "observation"])
    assert not torch.equal(blind["followers", "observation"], empty["followers", "observation"])
    # driving through it: the leader never collides; a follower pays the penalty on contact,
    # once, and nothing ends
    on_leader = (float(leader[0]), float(leader[1]) + 5.0, 3.0)
    assert int(_zero_step(_one_disc_env(8, on_leader))["leader", "event"]) == 0
    assert int(_zero_step(_one_disc_env(0, on_leader))["leader", "event"]) == Event.OBSTACLE
    on_follower = (float(follower[0]), float(follower[1]) + 2.5, 0.4)  # crossed on the route
    env = _one_disc_env(8, on_follower)
    first = _zero_step(env)
    assert int(first["followers", "event"].abs().sum()) == 0 and not bool(first["done"])
    assert float(first["followers", "reward_terms", "collision"][0, 0, 0]) == -100.0
    assert float(first["followers", "reward_terms", "collision"][0, 1, 0]) == 0.0
    assert env.follower_only_contact[0].tolist() == [True, False]
    td = first.clone()
    td["leader", "action"] = torch.zeros(1, 1, 1)
    td["followers", "action"] = torch.zeros(1, 2, 2)
    env.obstacles[0, 8, :2] = env.position[0, 1]  # the first follower: still in contact
    second = env.step(td)["next"]
    assert float(second["followers", "reward_terms", "collision"].abs().sum()) == 0.0
    regular = _zero_step(_one_disc_env(0, on_follower))
    assert int(regular["followers", "event"][0, 0, 0]) == Event.ROUTE and bool(regular["done"])


def test_follower_turn_change_term_and_turn_rate_observation():
    cfg = dict(follower_turn_change_weight=0.5, follower_sees_turn_rate=True)
    env = FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0, **cfg)
    td = env.reset()
    plain = FormationEnv("paper-3", num_envs=1, obstacles=[], seed=0)
    assert (
        td["followers", "observation"].shape[-1]
        == plain.reset()["followers", "observation"].shape[-1] + 1
    )
    values, seen = [], []
    # f1: 0 -> full left, steady, full left -> full right; f2 never turns
    for command in (1.0, 1.0, -1.0):
        td["leader", "action"] = torch.zeros(1, 1, 1)
        td["followers", "action"] = torch.tensor([[[command, 0.0], [0.0, 0.0]]])
        td = env.step(td)["next"]
        values.append(td["followers", "reward_terms", "turn_change"][0, :, 0].tolist())
        seen.append(td["followers", "observation"][0, :, -1].tolist())
    assert [v[0] for v in values] == pytest.approx([-0.5 * 0.25, 0.0, -0.5], abs=1e-6)
    assert [v[1] for v in values] == [0.0, 0.0, 0.0]
    torch.testing.assert_close(
        torch.tensor(seen), torch.tensor([[1.0, 0.0], [1.0, 0.0], [-1.0, 0.0]])
    )
    # off by default: the term is there, and zero
    td = plain.reset()
    td["leader", "action"] = torch.zeros(1, 1, 1)
    td["followers", "action"] = torch.ones(1, 2, 2)
    assert plain.step(td)["next", "followers", "reward_terms", "turn_change"].abs().max() == 0
    with pytest.raises(ValueError, match="follower_turn_change_weight"):
        EnvConfig().replace(follower_turn_change_weight=-1.0)


CHAIN = "recipes/formations/chain-3.yaml"


def test_leader_width_scale_widens_what_the_leader_works_with_and_not_the_slots():
    cfg = EnvConfig().replace(
        leader_width_scale_max=3.0, leader_sees_half_width=True, leader_turn_speed_fraction=1.0
    )
    env = FormationEnv("paper-3", num_envs=256, seed=0, config=cfg)
    td = env.reset()
    tree = env.formation
    factor = env._half_width / tree.half_width()
    assert float(factor.min()) >= 1.0 and float(factor.max()) <= 3.0 and float(factor.std()) > 0.4
    torch.testing.assert_close(env._radius / tree.radius(), factor)  # one factor per episode
    torch.testing.assert_close(env._slot_distance, tree.distances.expand(256, -1))
    torch.testing.assert_close(env._turn_range[:, 0], leader_turn_range(cfg.vehicles, env._radius))
    seen = td["leader", "observation"][:, 0, -1]  # the half-width column, last here
    torch.testing.assert_close(seen, env._half_width / cfg.sensing.sensing_range)
    again = FormationEnv("paper-3", num_envs=256, seed=0, config=cfg)
    again.reset()
    assert torch.equal(again._half_width, env._half_width)
    assert cfg.evaluation().randomization.leader_width_scale_max == 1.0
    with pytest.raises(ValueError, match="leader_width_scale_max must be >= 1"):
        EnvConfig().replace(leader_width_scale_max=0.5)
