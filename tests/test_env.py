import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import check_env_specs

from formation import (
    LEFT,
    RIGHT,
    EnvConfig,
    Event,
    Follower,
    Formation,
    FormationEnv,
    FormationError,
)
from formation.geometry import push_out_of_discs


def act(env, leader=0.0, followers=None):
    """A constant action TensorDict: followers (N, 2) or a broadcastable value."""
    b, n = env.num_envs, env.num_followers
    f = (
        torch.zeros(b, n, 2)
        if followers is None
        else torch.as_tensor(followers, dtype=torch.float32).expand(b, n, 2).clone()
    )
    return TensorDict(
        {"leader": {"action": torch.full((b, 1, 1), float(leader))}, "followers": {"action": f}},
        batch_size=[b],
    )


def run_until_done(env, action, limit=400):
    td = env.reset()
    for _ in range(limit):
        td = env.step(td.update(action))
        nxt = td["next"]
        if nxt["done"].any():
            return nxt
        td = nxt
    raise AssertionError("episode did not end")


def flags(nxt, group):
    return {k: nxt[group, k][0, :, 0].tolist() for k in ("terminated", "truncated", "done")}


@pytest.mark.parametrize("preset", ["paper-3", "paper-5", "paper-9"])
@pytest.mark.parametrize("num_envs", [1, 7])
def test_check_env_specs(preset, num_envs):
    env = FormationEnv(preset, num_envs=num_envs, seed=1)
    check_env_specs(env, seed=3)
    td = env.rand_step(env.reset())
    assert td["followers", "action"].shape == (num_envs, env.num_followers, 2)
    assert td["leader", "action"].shape == (num_envs, 1, 1)
    assert td["next", "followers", "reward"].shape == (num_envs, env.num_followers, 1)
    assert td["next", "followers", "terminated"].shape == (num_envs, env.num_followers, 1)


def test_observation_size_does_not_depend_on_formation_size():
    sizes = {
        FormationEnv(f, num_envs=2).observation_spec["followers", "observation"].shape[-1]
        for f in ("paper-3", "paper-5", "paper-9", Formation.recursive(3))
    }
    assert len(sizes) == 1


def test_public_api_example():
    env = FormationEnv(formation=Formation.preset("paper-9"), num_envs=64, seed=0)
    td = env.rand_step(env.reset())
    assert td["next", "followers", "slot"].shape == (64, 8, 2)
    env = FormationEnv(formation="paper-3", num_envs=8, obstacles=[(0.0, 0.0, 15.0)], seed=0)
    assert torch.equal(env.obstacles[:, 0], torch.tensor([0.0, 0.0, 15.0]).expand(8, 3))
    env = FormationEnv(formation="paper-3", num_envs=2, obstacles=[])
    assert float(env.obstacles[..., 2].max()) == 0.0


# ---------------------------------------------------------------- the termination table (SPEC §7)
def test_leader_reaches_target():
    env = FormationEnv("paper-3", obstacles=[], target=(-200.0, -180.0))
    nxt = run_until_done(env, act(env))
    assert int(nxt["event"]) == Event.GOAL
    assert flags(nxt, "leader") == {"terminated": [True], "truncated": [False], "done": [True]}
    assert flags(nxt, "followers")["truncated"] == [True, True]
    assert flags(nxt, "followers")["terminated"] == [False, False]
    assert bool(nxt["terminated"]) and not bool(nxt["truncated"])
    assert float(nxt["leader", "reward_terms", "goal"]) == 100.0


def test_leader_hits_obstacle():
    env = FormationEnv("paper-3", obstacles=[(-200.0, -194.0, 2.0)])
    nxt = run_until_done(env, act(env))
    assert int(nxt["step_count"]) == 1
    assert int(nxt["event"]) == Event.OBSTACLE
    assert int(nxt["leader", "event"]) == Event.OBSTACLE
    assert flags(nxt, "leader")["terminated"] == [True]
    assert flags(nxt, "followers") == {
        "terminated": [False, False],
        "truncated": [True, True],
        "done": [True, True],
    }
    progress = float(nxt["leader", "reward_terms", "progress"])
    assert 0.6 < progress < 0.8  # heading north, the target lies at 45 degrees
    assert float(nxt["leader", "reward"]) == pytest.approx(-100.0 + progress)


def test_leader_leaves_map():
    env = FormationEnv("paper-3", obstacles=[], leader_start=(-100.0, 230.0), start_margin=0.0)
    nxt = run_until_done(env, act(env))
    assert int(nxt["event"]) == Event.OUT_OF_MAP
    assert flags(nxt, "leader")["terminated"] == [True]
    assert flags(nxt, "followers")["truncated"] == [True, True]


def test_collision_along_the_route_of_one_follower():
    # a thin disc on f1's first chord (-210,-210) -> (-210,-205): both ends are clear
    env = FormationEnv("paper-3", obstacles=[(-210.0, -207.5, 0.5)])
    nxt = run_until_done(env, act(env))
    assert int(nxt["step_count"]) == 1
    assert int(nxt["event"]) == Event.ROUTE
    assert nxt["followers", "event"][0, :, 0].tolist() == [Event.ROUTE, Event.NONE]
    assert flags(nxt, "followers") == {
        "terminated": [True, False],
        "truncated": [False, True],
        "done": [True, True],
    }
    assert flags(nxt, "leader") == {"terminated": [False], "truncated": [True], "done": [True]}
    assert bool(nxt["terminated"]) and not bool(nxt["truncated"])
    assert float(nxt["followers", "reward_terms", "collision"][0, 0]) == -100.0
    assert float(nxt["leader", "reward_terms", "collision"]) == 0.0


def test_follower_hits_obstacle_at_next_state():
    env = FormationEnv("paper-3", obstacles=[(-190.0, -204.0, 1.0)])
    nxt = run_until_done(env, act(env))
    assert nxt["followers", "event"][0, :, 0].tolist() == [Event.NONE, Event.OBSTACLE]
    assert flags(nxt, "followers")["terminated"] == [False, True]
    assert flags(nxt, "leader")["truncated"] == [True]


def test_follower_leaves_map():
    env = FormationEnv("paper-3", obstacles=[], leader_start=(-235.0, 0.0), start_margin=2.0)
    nxt = run_until_done(env, act(env, followers=[[1.0, 1.0], [0.0, 0.0]]))
    assert nxt["followers", "event"][0, :, 0].tolist() == [Event.OUT_OF_MAP, Event.NONE]
    assert flags(nxt, "followers") == {
        "terminated": [True, False],
        "truncated": [False, True],
        "done": [True, True],
    }
    assert flags(nxt, "leader")["truncated"] == [True]


def test_vehicle_collision_terminates_both_vehicles():
    env = FormationEnv("paper-3", obstacles=[])
    nxt = run_until_done(env, act(env, followers=[[-1.0, 0.0], [1.0, 0.0]]))
    assert int(nxt["event"]) == Event.VEHICLE
    assert nxt["followers", "event"][0, :, 0].tolist() == [Event.VEHICLE, Event.VEHICLE]
    assert flags(nxt, "followers")["terminated"] == [True, True]
    assert flags(nxt, "leader") == {"terminated": [False], "truncated": [True], "done": [True]}


def test_leader_hit_by_a_follower_is_terminated_too():
    env = FormationEnv("paper-3", obstacles=[])
    # f1 speeds up and cuts right, into the leader's path (found by a sweep over turn rates)
    nxt = run_until_done(env, act(env, followers=[[-0.08, 1.0], [0.0, -1.0]]))
    assert int(nxt["event"]) == Event.VEHICLE
    assert int(nxt["leader", "event"]) == Event.VEHICLE
    assert flags(nxt, "leader")["terminated"] == [True]
    assert flags(nxt, "followers")["terminated"] == [True, False]
    assert float(nxt["leader", "reward_terms", "collision"]) == -100.0


def test_time_limit_truncates_everyone():
    env = FormationEnv("paper-3", obstacles=[], max_steps=3)
    nxt = run_until_done(env, act(env))
    assert int(nxt["step_count"]) == 3
    assert int(nxt["event"]) == Event.TIME_LIMIT
    assert flags(nxt, "leader") == {"terminated": [False], "truncated": [True], "done": [True]}
    assert flags(nxt, "followers")["truncated"] == [True, True]
    assert not bool(nxt["terminated"]) and bool(nxt["truncated"])


# ---------------------------------------------------------------- seeding and resets
def rollout(env, steps=60):
    gen = torch.Generator().manual_seed(123)
    td = env.reset()
    out = []
    for _ in range(steps):
        a = act(env)
        a["leader", "action"] = torch.rand(a["leader", "action"].shape, generator=gen) * 2 - 1
        a["followers", "action"] = torch.rand(a["followers", "action"].shape, generator=gen) * 2 - 1
        td, nxt = env.step_and_maybe_reset(td.update(a))
        out.append(td["next"].clone())
        td = nxt
    return torch.stack(out, 1)


def test_follower_slot_clearance_tracks_the_slot_pushed_out_of_a_sensed_disc():
    slot = FormationEnv("paper-3", obstacles=[]).reset()["followers", "slot"][0, 0]
    # a 3 m disc whose centre lies 1 m east and 1 m north of follower 0's slot
    disc = (float(slot[0]) + 1.0, float(slot[1]) + 1.0, 3.0)
    plain = FormationEnv("paper-3", obstacles=[disc])
    pushed = FormationEnv(
        "paper-3", obstacles=[disc], config=EnvConfig(follower_slot_clearance=2.0)
    )
    assert float(pushed.obstacles[0, 0, 2]) == 3.0  # the disc is active
    td_plain, td = plain.reset(), pushed.reset()
    for key in ("slot", "slot_error", "position"):  # what the metrics read: the formation's slot
        assert torch.equal(td["followers", key], td_plain["followers", key])
    leader = td["leader", "position"][0, 0]
    d = float(torch.linalg.vector_norm(slot - leader))
    # the tracked slot: south-west of the centre by 3 + vehicle_radius (1) + 2 = 6 m
    tracked = torch.tensor([disc[0], disc[1]]) - 6.0 / math.sqrt(2.0)
    position, heading = td["followers", "position"][0, 0], float(td["followers", "heading"][0, 0])
    world = tracked - position
    forward = world[0] * math.cos(heading) + world[1] * math.sin(heading)
    left = -world[0] * math.sin(heading) + world[1] * math.cos(heading)
    obs, obs_plain = td["followers", "observation"][0], td_plain["followers", "observation"][0]
    assert torch.allclose(obs[0, :2], torch.stack((forward, left)) / d, atol=1e-5)
    assert not torch.allclose(obs[0, :2], obs_plain[0, :2])
    assert torch.equal(obs[1], obs_plain[1])  # follower 1's slot is clear of the disc
    assert torch.equal(obs[0, 2:], obs_plain[0, 2:])
    # the formation term pays the tracked slot's error, the metrics keep the slot's own
    after = pushed.step(td.update(act(pushed)))["next", "followers"]
    nxt = plain.step(td_plain.update(act(plain)))["next", "followers"]
    formation, formation_plain = (
        after["reward_terms", "formation"],
        nxt["reward_terms", "formation"],
    )
    assert float(formation[0, 1]) == float(formation_plain[0, 1])
    tracked_error = float(torch.linalg.vector_norm(after["observation"][0, 0, :2]))  # / d
    assert float(formation[0, 0]) == pytest.approx(-tracked_error, abs=1e-5)
    assert float(formation_plain[0, 0]) == pytest.approx(-float(nxt["slot_error"][0, 0]) / d)
    assert float(formation[0, 0]) != pytest.approx(float(formation_plain[0, 0]), abs=1e-3)
    assert torch.equal(after["slot_error"], nxt["slot_error"])
    # across the parent's heading instead: the slot keeps its component along that heading
    config = EnvConfig(follower_slot_clearance=2.0, follower_slot_push_across=True)
    td = FormationEnv("paper-3", obstacles=[disc], config=config).reset()
    angle = float(td["leader", "heading"][0, 0, 0]) + math.pi / 2
    across = torch.tensor([math.cos(angle), math.sin(angle)])
    tracked = push_out_of_discs(
        slot.view(1, 1, 2), torch.tensor([[disc]]), 3.0, None, across.view(1, 1, 2)
    )
    world = tracked.view(2) - position
    forward = world[0] * math.cos(heading) + world[1] * math.sin(heading)
    left = -world[0] * math.sin(heading) + world[1] * math.cos(heading)
    obs_across = td["followers", "observation"][0, 0, :2]
    assert torch.allclose(obs_across, torch.stack((forward, left)) / d, atol=1e-5)
    assert not torch.allclose(obs_across, obs[0, :2], atol=1e-3)
    with pytest.raises(ValueError, match="follower_slot_clearance must be >= 0"):
        EnvConfig(follower_slot_clearance=-1.0)
    with pytest.raises(ValueError, match="follower_slot_push_across needs"):
        EnvConfig(follower_slot_push_across=True)


def test_follower_near_field_block_reads_the_gaps_to_discs_and_vehicles():
    start = FormationEnv("paper-3", obstacles=[]).reset()["followers", "position"][0, 0]
    disc = (float(start[0]) - 9.0, float(start[1]), 4.0)  # its surface 5 m west of follower 0
    plain = FormationEnv("paper-3", obstacles=[disc])
    near = FormationEnv(
        "paper-3", obstacles=[disc], config=EnvConfig(follower_near_field_scale=8.0)
    )
    td_plain, td = plain.reset(), near.reset()
    k, k2 = near.config.num_sensed_obstacles, near.config.num_sensed_neighbours
    obs, obs_plain = td["followers", "observation"][0], td_plain["followers", "observation"][0]
    assert obs.shape[-1] == obs_plain.shape[-1] + k + k2
    assert torch.equal(obs[:, : obs_plain.shape[-1]], obs_plain)  # appended last
    pos = torch.cat((td["leader", "position"][0], td["followers", "position"][0]))
    r = near.config.vehicle_radius
    for j in range(2):  # each follower: the disc, then its two nearest vehicles
        p = pos[j + 1]
        to_disc = float(torch.linalg.vector_norm(p - torch.tensor(disc[:2]))) - disc[2] - r
        others = torch.linalg.vector_norm(pos - p, dim=-1)
        others = others[torch.arange(3) != j + 1].sort().values - 2 * r
        expected = [math.exp(-to_disc / 8.0), 0.0, 0.0, 0.0, *torch.exp(-others / 8.0).tolist()]
        assert obs[j, -(k + k2) :].tolist() == pytest.approx(expected, abs=1e-5)
    assert float(obs[0, -(k + k2)]) == pytest.approx(math.exp(-(5.0 - r) / 8.0), abs=1e-5)


def test_slot_error_wide_scale_appends_the_error_in_metres_at_that_scale():
    plain = FormationEnv("paper-5", num_envs=4, seed=2, slot_error_scale=2.0)
    wide = FormationEnv(
        "paper-5", num_envs=4, seed=2, slot_error_scale=2.0, slot_error_wide_scale=20.0
    )
    td_plain, td = plain.reset(), wide.reset()
    for _ in range(5):  # full turns at full throttle, so that the errors grow
        td = wide.step(td.update(act(wide, 1.0, [1.0, 1.0])))["next"]
    obs = td["followers", "observation"]
    error = obs[..., :2] * wide.slot_distance.view(1, -1, 1)  # body frame, m
    assert torch.allclose(obs[..., -2:], torch.tanh(error / 20.0), atol=1e-6)
    assert torch.allclose(obs[..., 29:31], torch.tanh(error / 2.0), atol=1e-6)
    assert obs.shape[-1] == td_plain["followers", "observation"].shape[-1] + 2
    assert float(error.abs().max()) > 20.0  # the wide features are not all saturated or zero
    with pytest.raises(ValueError, match="slot_error_wide_scale must be >= 0"):
        EnvConfig(slot_error_wide_scale=-2.0)


def test_follower_slot_velocity_is_the_slots_motion_relative_to_the_follower():
    env = FormationEnv("paper-9", num_envs=3, seed=4, follower_sees_slot_velocity=True)
    td = env.reset()
    # gentle constant turns at constant speeds: the slots move as the feature says
    turns = torch.tensor([0.1, -0.05, 0.08, 0.0, -0.1, 0.06, 0.02, -0.03])
    action = act(env, 0.2, torch.stack((turns, torch.zeros(8)), -1))
    td = env.step(td.update(action))["next"]
    before = env.formation_slots()
    predicted = env.slot_velocity()
    obs = td["followers", "observation"]
    after_td = env.step(td.update(action))["next"]
    moved = (env.formation_slots() - before) / env.config.dt  # m/s, world frame
    # the step's mean velocity: the mean of the two ends' (the headings turn within a step)
    assert torch.allclose((predicted + env.slot_velocity()) / 2, moved, atol=0.05)
    assert not torch.allclose(predicted, env.slot_velocity(), atol=0.05)
    heading, speed = td["followers", "heading"][..., 0], td["followers", "speed"][..., 0]
    cos, sin = torch.cos(heading), torch.sin(heading)
    rel = predicted - speed.unsqueeze(-1) * torch.stack((cos, sin), -1)
    forward = rel[..., 0] * cos + rel[..., 1] * sin
    left = -rel[..., 0] * sin + rel[..., 1] * cos
    vmax = env.config.follower_max_speed
    assert torch.allclose(obs[..., -2:], torch.stack((forward, left), -1) / vmax, atol=1e-5)
    assert float(obs[..., -1].abs().max()) > 0.01  # the turns move the slots sideways
    assert after_td["followers", "observation"].shape[-1] == obs.shape[-1]


def test_slot_velocity_swing_cap_clips_only_the_turns_part_of_the_seen_slot_velocity():
    """With the cap the seen slot velocity is the parent's velocity plus its turn's part clipped
    to +-cap (m/s); the slots' true motion (env.slot_velocity) is unchanged."""
    kwargs = dict(num_envs=3, seed=4, follower_sees_slot_velocity=True)
    envs = [FormationEnv("paper-9", **kwargs, slot_velocity_swing_cap=c) for c in (0.0, 1.0)]
    turns = torch.tensor([0.3, -0.2, 0.25, 0.0, -0.3, 0.15, 0.2, -0.1])
    out = []
    for env in envs:
        td = env.reset()
        action = act(env, 0.5, torch.stack((turns, torch.zeros(8)), -1))
        out.append(env.step(td.update(action))["next"])
    free, capped = envs
    assert torch.equal(free.slot_velocity(), capped.slot_velocity())
    parent = torch.cat((free.heading[:, :1], free.heading[:, 1:]), 1)[:, free.parent_index]
    parent_speed = torch.cat((free.speed[:, :1], free.speed[:, 1:]), 1)[:, free.parent_index]
    direction = torch.stack((torch.cos(parent), torch.sin(parent)), -1)
    swing = free.slot_velocity() - parent_speed.unsqueeze(-1) * direction  # (B, N, 2) m/s
    size = swing.norm(dim=-1, keepdim=True)
    assert float(size.max()) > 1.5  # some slots swing faster than the cap
    expected = parent_speed.unsqueeze(-1) * direction + swing * (1.0 / size.clamp_min(1.0))
    heading, speed = free.heading[:, 1:], free.speed[:, 1:]
    cos, sin = torch.cos(heading), torch.sin(heading)
    rel = expected - speed.unsqueeze(-1) * torch.stack((cos, sin), -1)
    seen = torch.stack(
        (rel[..., 0] * cos + rel[..., 1] * sin, -rel[..., 0] * sin + rel[..., 1] * cos), -1
    )
    vmax = capped.config.follower_max_speed
    obs_c, obs_f = out[1]["followers", "observation"], out[0]["followers", "observation"]
    assert torch.allclose(obs_c[..., -2:], seen / vmax, atol=1e-5)
    assert torch.equal(obs_c[..., :-2], obs_f[..., :-2])
    with pytest.raises(ValueError, match="slot_velocity_swing_cap must be >= 0"):
        EnvConfig(slot_velocity_swing_cap=-1.0)


def _turn_rates(env, command):
    """Each follower's turn rate over one step from the start at +command, rad/s ``(B, N)``."""
    nxt = env.step(env.reset().update(act(env, 0.0, [command, 0.0])))["next"]
    return (nxt["followers", "heading"][..., 0] - env.config.initial_heading) / env.config.dt


def test_follower_parent_turn_speed_caps_only_followers_with_followers():
    """paper-9 at +1 turn for every follower: l1 and l2 (children 20 m out) turn at 10 / 20 =
    0.5 rad/s, the leaves at follower_max_turn_rate; a small command turns all alike (the cap
    clips, it does not scale)."""
    cfg = EnvConfig(follower_parent_turn_speed=10.0)
    env = FormationEnv("paper-9", num_envs=3, obstacles=[], config=cfg)
    full = cfg.follower_max_turn_rate
    capped = torch.tensor([False, False, True, True, False, False, False, False])
    rate = _turn_rates(env, 1.0)
    torch.testing.assert_close(rate[:, capped], torch.full((3, 2), 0.5))
    torch.testing.assert_close(rate[:, ~capped], torch.full((3, 6), full))
    torch.testing.assert_close(_turn_rates(env, 0.3), torch.full((3, 8), 0.3 * full))
    off = FormationEnv("paper-9", num_envs=3, obstacles=[])
    torch.testing.assert_close(_turn_rates(off, 1.0), torch.full((3, 8), full))
    with pytest.raises(ValueError, match="follower_parent_turn_speed must be >= 0"):
        EnvConfig(follower_parent_turn_speed=-1.0)


def test_follower_parent_turn_speed_follows_each_episodes_tree_and_scale():
    """With a mix tree (every follower under the leader) and scaled formations, each env caps
    the followers that have followers in its own tree, at 10 m/s over its own scaled reach."""
    flat = Formation(
        [Follower(f"g{i}", "leader", 20.0 + 5 * i, LEFT if i % 2 else RIGHT) for i in range(8)]
    )
    cfg = EnvConfig(
        follower_parent_turn_speed=10.0, formation_scale_min=0.8, formation_scale_max=1.2
    )
    env = FormationEnv("paper-9", num_envs=16, config=cfg, mix=[flat], mix_share=0.5, seed=1)
    rate = _turn_rates(env, 1.0)
    p9 = (env.episode_parents() == env.parent_index).all(-1)  # (B,) envs that drew paper-9
    assert 0 < int(p9.sum()) < 16
    full = torch.full_like(rate, cfg.follower_max_turn_rate)
    torch.testing.assert_close(rate[~p9], full[~p9])
    reach = env._slot_distance[p9][:, 4]  # l1's first child's distance: 20 m x the scale
    expect = torch.minimum(10.0 / reach, full[p9][:, 0])
    torch.testing.assert_close(rate[p9][:, 2], expect)
    torch.testing.assert_close(rate[p9][:, [0, 1, 4, 5, 6, 7]], full[p9][:, :6])


def test_same_seed_same_rollout_and_global_rng_untouched():
    torch.manual_seed(0)
    before = torch.get_rng_state()
    a = rollout(FormationEnv("paper-5", num_envs=4, seed=7))
    assert torch.equal(torch.get_rng_state(), before)
    b = rollout(FormationEnv("paper-5", num_envs=4, seed=7))
    assert (a == b).all()
    env = FormationEnv("paper-5", num_envs=4, seed=7)
    env.set_seed(7)
    assert (rollout(env) == a).all()


def layouts_after_reset(seed):
    env = FormationEnv("paper-3", num_envs=4, seed=seed)
    env.reset()
    return env.obstacles


def test_different_seeds_different_layouts():
    a, b = layouts_after_reset(0), layouts_after_reset(1)
    assert torch.equal(a, layouts_after_reset(0))
    assert not torch.equal(a, b)
    # and the layouts of one batch differ from each other
    assert not torch.equal(a[0], a[1])


def test_partial_reset_only_resets_done_envs():
    env = FormationEnv("paper-3", num_envs=3, seed=0, obstacles=None)
    td = env.reset()
    for _ in range(5):
        td = env.step(td.update(act(env)))["next"]
    layouts = env.obstacles.clone()
    pos = env.position.clone()
    td["_reset"] = torch.tensor([[False], [True], [False]])
    out = env.reset(td)
    assert torch.equal(env.obstacles[0], layouts[0]) and torch.equal(env.obstacles[2], layouts[2])
    assert not torch.equal(env.obstacles[1], layouts[1])
    assert torch.equal(env.position[[0, 2]], pos[[0, 2]])
    assert torch.allclose(env.position[1], env.starts)
    assert out["step_count"].flatten().tolist() == [5, 0, 5]
    assert torch.allclose(out["followers", "position"][1], env.starts[1:])


def test_bank_layouts_are_fixed_and_shared():
    a = FormationEnv("paper-3", num_envs=5, obstacles="bank", seed=0)
    b = FormationEnv("paper-9", num_envs=5, obstacles="bank", seed=99)
    assert torch.equal(a.obstacles, b.obstacles)
    a.reset()
    assert torch.equal(a.obstacles, b.obstacles)


def test_large_formation_fits_the_map():
    env = FormationEnv(Formation.recursive(3), num_envs=2, obstacles="bank")
    bound = env.config.map_half_size - env.config.start_margin
    assert float(env.starts.abs().max()) <= bound
    td = env.reset()
    assert not td["done"].any()


# ---------------------------------------------------------------- bad input
def test_wrong_action_shape():
    env = FormationEnv("paper-3", num_envs=2)
    td = env.reset()
    td = td.update(act(env))
    td["followers", "action"] = torch.zeros(2, 2, 1)
    with pytest.raises(ValueError, match=r"\('followers', 'action'\) must have shape \(2, 2, 2\)"):
        env.step(td)


def test_nan_action():
    env = FormationEnv("paper-3", num_envs=2)
    td = env.reset().update(act(env))
    td["leader", "action"][1] = float("nan")
    with pytest.raises(ValueError, match="NaN"):
        env.step(td)
    assert int(env.step_count.sum()) == 0  # nothing was simulated


def test_bad_constructor_arguments():
    with pytest.raises(FormationError, match="unknown formation preset"):
        FormationEnv("paper-4")
    with pytest.raises(TypeError, match="unknown EnvConfig key.*max_step"):
        FormationEnv("paper-3", max_step=10)
    with pytest.raises(TypeError, match="must be an integer"):
        FormationEnv("paper-3", max_steps=1.5)
    with pytest.raises(ValueError, match="num_envs"):
        FormationEnv("paper-3", num_envs=0)
    with pytest.raises(ValueError, match="radius"):
        FormationEnv("paper-3", obstacles=[(0.0, 0.0, -1.0)])
    with pytest.raises(ValueError, match="obstacles must be"):
        FormationEnv("paper-3", obstacles="random")


def test_reward_terms_sum_to_reward():
    env = FormationEnv("paper-9", num_envs=4, seed=0)
    td = env.rand_step(env.reset())["next"]
    for g in ("leader", "followers"):
        total = sum(td[g, "reward_terms"].values())
        assert torch.allclose(total, td[g, "reward"])


def test_slot_error_matches_slot():
    env = FormationEnv("paper-9", num_envs=2, seed=0)
    td = env.reset()
    err = (td["followers", "slot"] - td["followers", "position"]).norm(dim=-1, keepdim=True)
    assert torch.allclose(err, td["followers", "slot_error"])
    # start: the formation shrunk by 1/sqrt(2), so every error is d (1 - 1/sqrt(2))
    expected = env.slot_distance * (1 - 1 / math.sqrt(2))
    assert torch.allclose(td["followers", "slot_error"][0, :, 0], expected, atol=1e-3)


def test_followers_see_the_walls_last():
    """follower_sees_walls appends the wall block of the followers' own positions."""
    from formation.observations import wall_features

    plain = FormationEnv("paper-3", num_envs=3, seed=0)
    check_env_specs(FormationEnv("paper-3", num_envs=3, follower_sees_walls=True), seed=1)
    env = FormationEnv("paper-3", num_envs=3, seed=0, follower_sees_walls=True)
    size = plain.observation_spec["followers", "observation"].shape[-1]
    assert env.observation_spec["followers", "observation"].shape[-1] == size + 6
    td = env.reset()
    for _ in range(3):
        td = env.step(td.update(act(env, 0.3, [0.5, -0.2])))["next"]
    obs = td["followers", "observation"]
    walls = wall_features(env.position[:, 1:], env.heading[:, 1:], env.config)
    assert torch.equal(obs[..., size:], walls)
    # the vehicles start near the south-west corner (-200, -200): both edges are in range
    assert (obs[..., -2:] < 1).all()
    # the other features are the plain env's, same seed and actions
    td = plain.reset()
    for _ in range(3):
        td = plain.step(td.update(act(plain, 0.3, [0.5, -0.2])))["next"]
    assert torch.equal(obs[..., :size], td["followers", "observation"])
