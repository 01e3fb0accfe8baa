"""Disturbances (formation.sim.disturbances): failing followers and their re-parenting, noisy
sensing, actuation delay; their config errors and their evaluation."""

import math

import pytest
import torch

from formation import EnvConfig, FormationEnv
from formation.control.classical import ClassicalController
from formation.evaluation import evaluate
from formation.evaluation.suites import suite
from formation.evaluation.tables import to_markdown
from formation.sim.disturbances import Faults, ancestor_matrix, noise_std
from formation.sim.formations import slot_positions
from formation.tree import Formation


def failures(k: int, **more) -> EnvConfig:
    return EnvConfig().replace(**{"disturbances.failures": k}, **more)


def brute_force_parents(parent_index: list[int], failed: list[bool]) -> list[int]:
    """Each follower's nearest surviving ancestor, by walking up the tree."""
    out = []
    for j in range(len(parent_index)):
        p = parent_index[j]
        while failed[p]:
            p = parent_index[p - 1]
        out.append(p)
    return out


def test_ancestor_matrix_of_a_chain_and_of_recursive_27():
    chain = Formation.chain(4)  # leader <- f1 <- f2 <- f3
    anc = ancestor_matrix(chain.parent_index, chain.depth)
    assert anc.tolist() == [
        [False, False, False, False],
        [True, False, False, False],
        [True, True, False, False],
        [True, True, True, False],
    ]
    tree = Formation.preset("recursive-27")
    anc = ancestor_matrix(tree.parent_index, tree.depth)
    levels = torch.cat((torch.zeros(1, dtype=torch.long), tree.levels))
    assert anc.sum(-1).tolist() == levels.tolist()  # a vehicle has as many ancestors as its level


@pytest.mark.parametrize("name", ["paper-9", "recursive-27"])
def test_reparenting_matches_walking_up_the_tree_in_every_env(name):
    tree = Formation.preset(name)
    b, n = 64, tree.num_vehicles
    faults = Faults(tree, failures(0), b, "cpu")
    faults.reset(
        torch.ones(b, dtype=torch.bool),
        tree.distances.expand(b, -1),
        tree.bearings.expand(b, -1),
        torch.Generator().manual_seed(0),
    )
    g = torch.Generator().manual_seed(1)
    faults.failed = torch.rand(b, n, generator=g) < 0.4
    faults.failed[:, 0] = False
    faults.step(torch.zeros(b, dtype=torch.long))
    parents = tree.parent_index.tolist()
    for e in range(b):
        expected = brute_force_parents(parents, faults.failed[e].tolist())
        assert faults.parents[e].tolist() == expected


def test_a_reparented_slot_is_where_the_formation_puts_that_vehicle():
    """With every vehicle at its nominal slot and one heading, the slot a follower gets from its
    new parent is its own nominal position: the formation keeps its shape."""
    tree = Formation.preset("recursive-27")
    b = 5
    faults = Faults(tree, failures(0), b, "cpu")
    faults.reset(
        torch.ones(b, dtype=torch.bool),
        tree.distances.expand(b, -1),
        tree.bearings.expand(b, -1),
        torch.Generator().manual_seed(0),
    )
    faults.failed[:, 1 + torch.arange(3)] = True  # the leader's three followers
    faults.failed[2, 1 + torch.arange(3, 9)] = True  # and, in env 2, their first followers too
    faults.step(torch.zeros(b, dtype=torch.long))
    assert bool((faults.parents != tree.parent_index).any())
    heading = 0.7
    nominal = tree.nominal_offsets()  # leader heading north
    turn = heading - math.pi / 2
    rot = torch.tensor([[math.cos(turn), -math.sin(turn)], [math.sin(turn), math.cos(turn)]])
    position = (nominal @ rot.T).expand(b, -1, -1)
    headings = torch.full((b, tree.num_vehicles), heading)
    slots = slot_positions(position, headings, faults.parents, faults.distance, faults.bearing)
    torch.testing.assert_close(slots, position[:, 1:], atol=1e-4, rtol=0)


def test_a_failed_follower_stops_and_stays_its_followers_reparent():
    env = FormationEnv("recursive-27", num_envs=8, obstacles=[], config=failures(2), seed=0)
    policy = ClassicalController(env)
    td = env.reset()
    steps = env._faults.fail_step.clone()
    vehicles = env._faults.fail_vehicle.clone()
    assert bool(((steps >= 40) & (steps <= 90)).all())  # 20-45 s at dt = 0.5 s
    assert bool((vehicles >= 1).all()) and bool((vehicles[:, 0] != vehicles[:, 1]).all())
    held = None
    for t in range(100):
        td = env.step(policy(td))["next"]
        if t == 95:
            held = env.position.clone()
    assert bool(env.failed.sum(-1).eq(2).all())
    assert not bool(env.failed[:, 0].any())
    failed = env.failed
    torch.testing.assert_close(env.position[failed], held[failed], atol=0, rtol=0)
    assert bool((env.speed[failed] == 0).all())
    parents = env.episode_parents()
    for e in range(8):
        expected = brute_force_parents(env.formation.parent_index.tolist(), failed[e].tolist())
        assert parents[e].tolist() == expected
    assert not bool(failed.gather(1, parents).any())  # nobody follows a failed vehicle
    # a failed follower earns nothing
    assert bool((td["followers", "reward"][failed[:, 1:]] == 0).all())


def test_a_partial_reset_keeps_the_reparented_slots_of_the_envs_that_go_on():
    tree = Formation.preset("paper-9")
    faults = Faults(tree, failures(1), 2, "cpu")
    every = torch.ones(2, dtype=torch.bool)
    distance, bearing = tree.distances.expand(2, -1), tree.bearings.expand(2, -1)
    faults.reset(every, distance, bearing, torch.Generator().manual_seed(0))
    faults.failed[:, 4] = True  # f4, the parent of f7 and f8
    faults.step(torch.zeros(2, dtype=torch.long))
    kept = (faults.parents[0].clone(), faults.distance[0].clone(), faults.bearing[0].clone())
    assert bool((kept[0] != tree.parent_index).any())
    faults.reset(torch.tensor([False, True]), distance, bearing, torch.Generator().manual_seed(1))
    assert faults.parents[0].equal(kept[0])
    assert faults.distance[0].equal(kept[1]) and faults.bearing[0].equal(kept[2])
    assert faults.parents[1].equal(tree.parent_index)
    assert faults.distance[1].equal(tree.distances) and faults.bearing[1].equal(tree.bearings)


def test_the_shield_refuses_an_actuation_delay():
    from formation.control.shield import SafetyShield
    from formation.evaluation.suites import run_suite

    delayed = EnvConfig().replace(**{"disturbances.actuation_delay": 1})
    env = FormationEnv("paper-3", num_envs=2, obstacles="bank", config=delayed, seed=0)
    with pytest.raises(ValueError, match="actuation_delay = 1"):
        SafetyShield(ClassicalController(env), env)
    entries = suite("delay")[:1]
    (row,) = run_suite("classical", entries, num_layouts=1, shield=True)
    assert "actuation_delay = 1" in row["refused"]


def test_a_failed_vehicle_is_sensed_as_a_disc():
    from formation.sim.disturbances import failed_discs
    from formation.sim.features import feature_slice

    env = FormationEnv("paper-3", num_envs=2, obstacles=[], config=failures(1), seed=0)
    env.reset()
    env._faults.failed[0, 1] = True  # f1 of env 0 out
    discs = failed_discs(env.obstacles, env.position, env._faults, env.config)
    assert discs.shape[1] == env.obstacles.shape[1] + 3
    torch.testing.assert_close(discs[0, -2, :2], env.position[0, 1])
    # sensed at the layouts' smallest disc (8 m), not the vehicle's 1 m no training disc has
    assert float(discs[0, -2, 2]) == env.config.obstacles.min_obstacle_radius == 8.0
    assert bool((discs[1, -3:, :2] > 1e5).all())  # env 1: nothing failed, nothing added
    td = env._observe(torch.zeros(2, 3, dtype=torch.long), torch.zeros(2, dtype=torch.long), None)
    block = td["followers", "observation"][..., feature_slice(env.config, "followers", "obstacles")]
    sensing = env.config.sensing
    radius = block[..., 3 * sensing.num_sensed_obstacles :]  # per sensed disc: r / range
    assert float(radius[0, 1, 0]) == pytest.approx(
        env.config.obstacles.min_obstacle_radius / sensing.sensing_range
    )  # f2 senses the failed f1 ...
    assert bool((radius[1] == 0).all())  # ... and no one in env 1 senses a disc


def test_no_disturbance_draws_nothing_and_the_default_is_unchanged():
    base = FormationEnv("paper-9", num_envs=4, obstacles=None, seed=3)
    off = FormationEnv("paper-9", num_envs=4, obstacles=None, seed=3, config=EnvConfig())
    base.reset(), off.reset()
    assert torch.equal(base.generator.get_state(), off.generator.get_state())
    assert base.episode_parents().equal(base.formation.parent_index.expand(4, -1))
    assert not bool(base.failed.any())


def _rollout(env, actions):
    td = env.reset()
    out = []
    for a_l, a_f in actions:
        td.set(("leader", "action"), a_l)
        td.set(("followers", "action"), a_f)
        td = env.step(td)["next"]
        out.append(td)
    return out


def _actions(env, steps, seed=0):
    g = torch.Generator().manual_seed(seed)
    b, nf = env.num_envs, env.num_followers
    return [
        (torch.rand(b, 1, 1, generator=g) * 2 - 1, torch.rand(b, nf, 2, generator=g) * 2 - 1)
        for _ in range(steps)
    ]


def test_noise_changes_the_observations_only():
    noisy_cfg = EnvConfig().replace(
        **{"disturbances.position_noise": 0.5, "disturbances.heading_noise": 0.05}
    )
    clean = FormationEnv("paper-5", num_envs=6, obstacles="bank", seed=0)
    noisy = FormationEnv("paper-5", num_envs=6, obstacles="bank", seed=0, config=noisy_cfg)
    actions = _actions(clean, 30)
    for a, b in zip(_rollout(clean, actions), _rollout(noisy, actions), strict=True):
        for key in ("position", "heading", "reward", "slot_error", "event"):
            assert torch.equal(a["followers", key], b["followers", key]), key
        assert torch.equal(a["leader", "position"], b["leader", "position"])
        assert not torch.equal(a["followers", "observation"], b["followers", "observation"])
        assert not torch.equal(a["leader", "observation"], b["leader", "observation"])


def test_the_training_noise_fades_out_and_is_never_in_evaluation():
    fade = {"training_position_noise": 0.5, "training_heading_noise": 0.05}
    fade |= {"training_noise_fade_start": 5, "training_noise_fade_end": 10}
    cfg = EnvConfig().replace(randomization=fade)
    assert [noise_std(cfg, t)[0] for t in (0, 5, 6, 9, 10, 50)] == pytest.approx(
        [0.5, 0.5, 0.4, 0.1, 0.0, 0.0]
    )
    assert noise_std(cfg.evaluation(), 0) == (0.0, 0.0)
    clean = FormationEnv("paper-5", num_envs=6, obstacles="bank", seed=0)
    noisy = FormationEnv("paper-5", num_envs=6, obstacles="bank", seed=0, config=cfg)
    actions = _actions(clean, 14)
    pairs = zip(_rollout(clean, actions), _rollout(noisy, actions), strict=True)
    for t, (a, b) in enumerate(pairs, 1):
        assert torch.equal(a["followers", "position"], b["followers", "position"])
        same = torch.equal(a["followers", "observation"], b["followers", "observation"])
        assert same == (t >= 10), t  # the bank draws nothing else: only the noise differs
    assert noisy.steps_taken == 14


def test_a_one_step_delay_applies_the_previous_action():
    delayed_cfg = EnvConfig().replace(**{"disturbances.actuation_delay": 1})
    plain = FormationEnv("paper-3", num_envs=3, obstacles="bank", seed=0)
    delayed = FormationEnv("paper-3", num_envs=3, obstacles="bank", seed=0, config=delayed_cfg)
    actions = _actions(plain, 20)
    zero = tuple(torch.zeros_like(a) for a in actions[0])
    late = _rollout(plain, [zero, *actions[:-1]])
    for a, b in zip(late, _rollout(delayed, actions), strict=True):
        for group in ("leader", "followers"):
            assert torch.equal(a[group, "position"], b[group, "position"])
            assert torch.equal(a[group, "observation"], b[group, "observation"])


@pytest.mark.parametrize(
    ("changes", "message"),
    [
        ({"disturbances.failures": -1}, "failures must be >= 0"),
        ({"disturbances.position_noise": -0.1}, "position_noise must be >= 0"),
        ({"disturbances.actuation_delay": -1}, "actuation_delay must be >= 0"),
        ({"randomization.training_position_noise": -0.1}, "training_position_noise must be"),
        (
            {"randomization.training_noise_fade_start": 9, "training_noise_fade_end": 5},
            "training_noise_fade_start <= _end",
        ),
        (
            {"disturbances.failure_earliest_time": 50.0, "disturbances.failure_latest_time": 40.0},
            "failure_earliest_time <= failure_latest_time",
        ),
    ],
)
def test_bad_disturbances_are_named(changes, message):
    with pytest.raises(ValueError, match=message):
        EnvConfig().replace(**changes)


def test_more_failures_than_followers_or_a_window_past_the_episode_are_refused():
    with pytest.raises(ValueError, match="only 2 followers"):
        FormationEnv("paper-3", config=failures(3))
    late = failures(1).replace(
        disturbances={"failure_earliest_time": 300.0, "failure_latest_time": 400.0}
    )
    with pytest.raises(ValueError, match="before the episode's limit"):
        FormationEnv("paper-3", config=late)
    past = failures(1).replace(**{"world.max_steps": 60})  # 30 s, the window ends at 45 s
    with pytest.raises(ValueError, match="so that every drawn failure happens"):
        FormationEnv("paper-3", config=past)
    at_reset = failures(1).replace(**{"disturbances.failure_earliest_time": 0.0})
    with pytest.raises(ValueError, match="at least world.dt = 0.5 s"):
        FormationEnv("paper-3", config=at_reset)


def test_evaluation_counts_failures_and_leaves_failed_followers_out_of_the_error():
    result = evaluate("classical", "paper-9", config=failures(1), num_layouts=4)
    assert result["failures"]["failed_per_episode"] == 1.0
    assert 0.0 <= result["failures"]["hit_failed_rate"] <= 1.0
    assert "hit failed" in to_markdown([result])
    plain = evaluate("classical", "paper-9", num_layouts=4)
    assert "failures" not in plain and "hit failed" not in to_markdown([plain])


def test_the_failure_and_noise_suites():
    labels = [e.label for e in suite("failures")]
    assert labels[0] == "paper-5 1 failed" and len(labels) == 6
    entries = suite("noise") + suite("delay")
    assert [e.env.get("disturbances.actuation_delay") for e in entries] == [None] * 4 + [1] * 4
    assert all(e.env.get("disturbances.position_noise") == 0.5 for e in entries[:4])
    for entry in entries:  # every entry builds its env
        EnvConfig().replace(**entry.env)


def test_the_episode_state_holds_the_failures_and_the_delay_queue():
    from formation.sim.episode_state import episode_state, load_episode_state

    cfg = failures(2).replace(**{"disturbances.actuation_delay": 1})
    env = FormationEnv("paper-9", num_envs=4, obstacles="bank", config=cfg, seed=0)
    actions = _actions(env, 120)
    _rollout(env, actions[:100])  # both failures are due by step 90
    saved = episode_state(env)
    assert bool(saved["_faults.failed"].any()) and "_delay._queue" in saved
    other = FormationEnv("paper-9", num_envs=4, obstacles="bank", config=cfg, seed=7)
    other.reset()
    load_episode_state(other, saved)
    for a_l, a_f in actions[100:]:
        for e in (env, other):
            td = e.full_action_spec.zero()
            td.set(("leader", "action"), a_l)
            td.set(("followers", "action"), a_f)
            e.step(td)
        assert torch.equal(env.position, other.position)
        assert torch.equal(env.episode_parents(), other.episode_parents())
    with pytest.raises(ValueError, match="no '_faults.failed'"):
        load_episode_state(other, {k: v for k, v in saved.items() if k != "_faults.failed"})


def test_the_larger_sensed_disc_of_a_failed_vehicle_is_not_a_contact():
    from formation.sim.events import Event

    env = FormationEnv("paper-3", num_envs=1, obstacles=[], config=failures(1), seed=0)
    td = env.reset()
    env._faults.failed[0, 1] = True  # f1 out ...
    env.speed.zero_()
    env.position[0, 2] = env.position[0, 1] + torch.tensor([0.0, 4.0])  # ... f2 4 m beside it
    td.set(("leader", "action"), torch.zeros(1, 1, 1))
    td.set(("followers", "action"), torch.tensor([[[0.0, -1.0], [0.0, -1.0]]]))  # brake
    nxt = env.step(td)["next"]
    # f2 senses a disc whose surface is 4 m inside it (8-m radius) yet touches nothing: contacts
    # are the 1-m vehicles' discs (2 m apart)
    assert int(nxt["event"]) == int(Event.NONE) and not bool(nxt["done"].any())
