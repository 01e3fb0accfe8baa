"""formation.models: the networks, weight averaging of actor snapshots and its window."""

import pytest
import torch

from formation import Formation, FormationEnv
from formation.models import (
    GROUPS,
    NetworkConfig,
    average_weights,
    averaging_window_start,
    load_policy,
    make_critic,
    make_policy,
)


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


def test_critic_layer_norm_normalises_each_hidden_layer_of_the_critic_only():
    """network.critic_layer_norm: a LayerNorm after each hidden layer of the critic, whose
    output keeps its shape; the actor is built as without it (same parameter names)."""
    env = FormationEnv("paper-3", num_envs=3, seed=0)
    net = NetworkConfig(num_cells=32, critic_layer_norm=True)
    critic = make_critic(env, "followers", net)
    norms = [m for m in critic.modules() if isinstance(m, torch.nn.LayerNorm)]
    assert [m.normalized_shape for m in norms] == [(32,), (32,)]
    plain = make_critic(env, "followers", NetworkConfig(num_cells=32))
    assert not any(isinstance(m, torch.nn.LayerNorm) for m in plain.modules())
    td = make_policy(env, net)(env.reset())
    assert critic(td)["followers", "state_action_value"].shape == (3, 2, 1)
    names = [set(a.state_dict()) for a in (make_policy(env, net), make_policy(env))]
    assert names[0] == names[1]
