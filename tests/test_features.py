"""The observation-feature registry: layouts, sizes, bounds and names all come from one table."""

import pytest
import torch

from formation import EnvConfig, FormationEnv
from formation.sim.features import (
    FEATURES,
    feature_slice,
    observation_layout,
    observation_size,
    raw_bounds,
)

TRAINED = EnvConfig().replace(
    slot_error_scale=2.0,
    leader_sees_half_width=True,
    leader_sees_turn_range=True,
    leader_sees_turn_rate=True,
    follower_sees_turn_rate=True,
)


def test_default_layout_is_the_task_definition():
    cfg = EnvConfig()
    assert observation_layout(cfg, "leader") == [
        ("target", slice(0, 3)),
        ("obstacles", slice(3, 19)),
    ]
    assert [name for name, _ in observation_layout(cfg, "followers")] == [
        "slot_error",
        "relative_heading",
        "speed",
        "parent_turn_rate",
        "obstacles",
        "neighbours",
    ]
    assert (observation_size(cfg, "leader"), observation_size(cfg, "followers")) == (19, 29)


def test_optional_features_come_last_in_declaration_order():
    names = [name for name, _ in observation_layout(TRAINED, "followers")]
    assert names[-2:] == ["slot_error_fine", "turn_rate"]
    assert observation_size(TRAINED, "leader") == 22
    assert observation_size(TRAINED, "followers") == 32
    assert feature_slice(TRAINED, "followers", "parent_turn_rate") == slice(6, 7)
    with pytest.raises(KeyError, match="no feature 'turn_rate'"):
        feature_slice(EnvConfig(), "followers", "turn_rate")
    with pytest.raises(ValueError, match="group must be"):
        observation_size(EnvConfig(), "others")


def test_names_are_unique_within_a_group():
    for group in ("leader", "followers"):
        names = [f.name for f in FEATURES if f.group == group]
        assert len(names) == len(set(names))


@pytest.mark.parametrize("config", [EnvConfig(), TRAINED], ids=["task", "trained"])
@pytest.mark.parametrize("group", ["leader", "followers"])
def test_env_observations_follow_the_layout_and_its_bounds(config, group):
    env = FormationEnv("paper-5", num_envs=8, config=config, seed=1)
    low, high = raw_bounds(env, group)
    size = observation_size(config, group)
    assert env.observation_spec[group, "observation"].shape[-1] == size == len(low) == len(high)
    td = env.rollout(60, break_when_any_done=False)
    obs = td["next", group, "observation"]
    assert obs.shape[-1] == size and torch.isfinite(obs).all()
    low, high = torch.tensor(low), torch.tensor(high)
    assert (obs >= low - 1e-5).all() and (obs <= high + 1e-5).all()
    # each feature's slice holds what its compute gives: the obstacle block is the sensed one
    where = feature_slice(config, group, "obstacles")
    assert where.stop - where.start == 4 * config.sensing.num_sensed_obstacles


def test_turn_rate_feature_reads_the_last_turn():
    env = FormationEnv("paper-3", num_envs=2, config=TRAINED, obstacles=[], seed=0)
    td = env.reset()
    td["leader", "action"] = torch.full((2, 1, 1), 0.5)
    td["followers", "action"] = torch.tensor([[[1.0, 0.0], [-1.0, 0.0]]] * 2)
    nxt = env.step(td)["next"]
    leader = nxt["leader", "observation"][..., feature_slice(TRAINED, "leader", "turn_rate")]
    torch.testing.assert_close(leader, torch.full((2, 1, 1), 0.5))
    own = nxt["followers", "observation"][..., feature_slice(TRAINED, "followers", "turn_rate")]
    torch.testing.assert_close(own.squeeze(-1), torch.tensor([[1.0, -1.0]] * 2))
    parent = nxt["followers", "observation"][..., 6]
    torch.testing.assert_close(
        parent, torch.full((2, 2), 0.5 * float(env.turn_range[0, 0]) / (torch.pi / 6))
    )
