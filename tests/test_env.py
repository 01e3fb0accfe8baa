import math

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import check_env_specs

from formation import (
    Event,
    Formation,
    FormationEnv,
    FormationError,
    evaluation_bank,
)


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


# ---------------------------------------------------------------- the termination table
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


def _turn_rates(env, command):
    """Each follower's turn rate over one step from the start at +command, rad/s ``(B, N)``."""
    nxt = env.step(env.reset().update(act(env, 0.0, [command, 0.0])))["next"]
    return (
        nxt["followers", "heading"][..., 0] - env.config.vehicles.initial_heading
    ) / env.config.world.dt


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
    bound = env.config.world.map_half_size - env.config.world.start_margin
    assert float(env.starts.abs().max()) <= bound
    td = env.reset()
    assert not td["done"].any()


@pytest.mark.parametrize("layouts", ["bank", "validation"])
def test_fixed_layouts_keep_the_start_clearance_of_a_moved_leader(layouts):
    # the banks are drawn around the paper's leader start; recursive-27 starts its leader
    # 71 m from it, where 17 of the 100 bank layouts had a disc within 60 m
    env = FormationEnv(Formation.recursive(3), num_envs=100, obstacles=layouts)
    discs, leader = env.obstacles, env.starts[0]
    assert float((leader - torch.tensor(env.config.world.leader_start)).norm()) > 60.0
    if layouts == "bank":  # the count docs/task.md gives
        bank = evaluation_bank()
        near = (bank[..., :2] - leader).norm(dim=-1) - bank[..., 2] < 60.0
        assert int((near & (bank[..., 2] > 0)).any(-1).sum()) == 17
    active = discs[..., 2] > 0
    surface = (discs[..., :2] - leader).norm(dim=-1) - discs[..., 2]
    assert float(surface[active].min()) >= env.config.obstacles.start_clearance
    paper = FormationEnv("paper-9", num_envs=100, obstacles=layouts)
    kept = (env.obstacles == paper.obstacles).all(-1) | ~active
    assert bool(kept.all())  # only discs are removed, none moved
    assert int(active.sum()) < int((paper.obstacles[..., 2] > 0).sum())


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
