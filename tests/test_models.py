"""formation.models: the networks, weight averaging of actor snapshots and its window, and
reusing a checkpoint's policy in an env of its observation layout."""

import pytest
import torch

from formation import EnvConfig, Formation, FormationEnv
from formation.models import (
    GROUPS,
    CheckpointError,
    ObservationLayoutError,
    average_weights,
    averaging_window_start,
    env_from_checkpoint,
    load_checkpoint,
    load_policy,
    make_critic,
    make_policy,
)
from formation.views.pettingzoo import FormationParallelEnv


def _snapshot(policy) -> dict:
    actors = zip(GROUPS, policy, strict=True)
    return {g: {k: v.clone() for k, v in a.state_dict().items()} for g, a in actors}


def test_average_weights_is_the_elementwise_mean_and_drives_any_formation_size():
    env = FormationEnv(Formation.preset("paper-3"), num_envs=2, seed=0)
    snaps = []
    for seed in range(3):
        torch.manual_seed(seed)
        policy = make_policy(env)
        policy(env.reset())  # materialise the lazy layers
        snaps.append(_snapshot(policy))
    mean = average_weights(snaps)
    key = "module.0.module.params.0.weight"
    for g in GROUPS:
        expected = (snaps[0][g][key] + snaps[1][g][key] + snaps[2][g][key]) / 3
        torch.testing.assert_close(mean[g][key], expected)
        assert not torch.equal(mean[g][key], snaps[2][g][key])
    assert average_weights(snaps[-1:])[GROUPS[1]][key].equal(snaps[-1][GROUPS[1]][key])
    # the averaged followers load into a formation of another size
    big = FormationEnv(Formation.preset("paper-9"), num_envs=2, seed=0)
    out = load_policy({"actors": mean, "network": {}}, big)(big.reset())
    assert out["followers", "action"].shape == (2, 8, 2)


def test_average_weights_refuses_mismatched_snapshots():
    with pytest.raises(ValueError, match="at least one snapshot"):
        average_weights([])
    a = {"leader": {"w": torch.zeros(2)}, "followers": {"w": torch.zeros(2)}}
    b = {"leader": {"w": torch.ones(2)}}
    with pytest.raises(ValueError, match="different networks"):
        average_weights([a, b])
    c = {"leader": {"w": torch.ones(2)}, "followers": {"v": torch.ones(2)}}
    with pytest.raises(ValueError, match="different networks"):
        average_weights([a, c])


def test_averaging_window_is_a_share_of_the_planned_frames():
    # full length: the last 65 % of 1,088,000 frames, the same window at every validation
    assert averaging_window_start(704_000, 1_088_000, 0.65) == pytest.approx(380_800)
    assert averaging_window_start(1_088_000, 1_088_000, 0.65) == pytest.approx(380_800)
    # a run stopped before the window (a time budget): the latest snapshot alone
    assert averaging_window_start(320_000, 1_088_000, 0.65) == 320_000
    assert averaging_window_start(320_000, 1_088_000, 1.0) == 0


def test_critics_score_each_vehicle_of_any_group_size():
    env = FormationEnv("paper-5", num_envs=3, seed=0)
    td = make_policy(env)(env.reset())
    for group, n in (("leader", 1), ("followers", 4)):
        assert make_critic(env, group)(td)[group, "state_action_value"].shape == (3, n, 1)


@pytest.fixture
def recipe(recipe_sensing) -> EnvConfig:
    return recipe_sensing.replace(
        vehicles={"leader_turn_speed_fraction": 1.0},
        randomization={"formation_scale_max": 2.5, "start_jitter": 0.5},
    )


def test_load_policy_names_the_differing_observation_options(tiny_checkpoint, recipe):
    """A checkpoint of the recipe's observation options on an env of the default ones: an
    error naming the options and how to build a matching env, not a tensor size mismatch."""
    path = tiny_checkpoint(env_config=recipe)
    with pytest.raises(ObservationLayoutError) as err:
        load_policy(path, FormationEnv("paper-9"))
    message = str(err.value)
    assert isinstance(err.value, CheckpointError) and str(path) in message
    assert "leader observations of 22 values in the checkpoint, 19 in the env" in message
    assert "followers observations of 32 values in the checkpoint, 29 in the env" in message
    for key in ("slot_error_scale", "leader_sees_half_width", "leader_sees_turn_range"):
        assert f"sensing.{key} (checkpoint" in message
    for key in ("leader_sees_turn_rate", "follower_sees_turn_rate"):
        assert f"sensing.{key} (checkpoint" in message
    assert "env_from_checkpoint(path, formation=..., num_envs=...)" in message
    # the same sizes, another feature: still refused
    turn_range = recipe.replace(leader_sees_turn_rate=False)
    ckpt = load_checkpoint(tiny_checkpoint("range.pt", env_config=turn_range))
    turn_rate = FormationEnv("paper-3", config=recipe.replace(leader_sees_turn_range=False))
    with pytest.raises(ObservationLayoutError) as err:
        load_policy(ckpt, turn_rate)
    assert "values in the checkpoint" not in str(err.value)
    assert "sensing.leader_sees_turn_range (checkpoint True, env False)" in str(err.value)
    assert "sensing.leader_sees_turn_rate (checkpoint False, env True)" in str(err.value)
    # a scale of a feature is no layout change: the policy loads
    load_policy(ckpt, FormationEnv("paper-3", config=turn_range.replace(sensing_range=80.0)))
    # without a stored env config: the sizes alone
    bare = load_checkpoint(tiny_checkpoint("bare.pt", env_config=recipe))
    del bare["env_config"]
    with pytest.raises(ObservationLayoutError, match="22 values in the checkpoint, 19 in"):
        load_policy(bare, FormationEnv("paper-3"))


def test_env_from_checkpoint_builds_any_formation_in_the_checkpoint_physics(
    tiny_checkpoint, recipe
):
    path = tiny_checkpoint(env_config=recipe)
    env = env_from_checkpoint(path, "paper-9", num_envs=2, max_steps=30, seed=1)
    assert env.num_envs == 2 and env.num_followers == 8
    assert env.config.sensing == recipe.sensing and env.config.vehicles == recipe.vehicles
    assert env.config.randomization == EnvConfig().randomization  # training draws off
    assert env.config.world.max_steps == 30  # an override on top
    out = load_policy(path, env)(env.reset())
    assert out["followers", "action"].shape == (2, 8, 2)
    # the views accept it; the default formation is the checkpoint's (paper-3 here)
    view = FormationParallelEnv(env=env_from_checkpoint(path))
    obs, _ = view.reset(seed=0)
    assert obs["follower_0"].shape == (32,) and len(view.possible_agents) == 3
    with pytest.raises(TypeError, match="config from the checkpoint"):
        env_from_checkpoint(path, config=EnvConfig())
    # a recipe checkpoint stores its training formation: the default
    stored = {**load_checkpoint(path), "formation": Formation.preset("paper-5").to_dict()}
    assert env_from_checkpoint(stored).num_vehicles == 5
