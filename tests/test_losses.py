"""formation.training.losses: DDPGLoss with the penalty on the actor's pre-tanh output; the
fused soft update."""

import math

import pytest
import torch
from torchrl.objectives import SoftUpdate, ValueEstimators

from formation import FormationEnv
from formation.models import NetworkConfig, make_actor, make_critic
from formation.training.losses import ForeachSoftUpdate, PreactivationPenaltyDDPGLoss, group_keys

NET = NetworkConfig(num_cells=16, depth=1)


def _loss(group: str, weight: float, seed: int = 0, **teacher):
    torch.manual_seed(seed)
    env = FormationEnv("paper-3", num_envs=4, seed=seed)
    actor, critic = make_actor(env, group, NET), make_critic(env, group, NET)
    batch = env.rollout(3, break_when_any_done=False).reshape(-1)
    with torch.no_grad():
        actor(batch.clone())
        critic(batch.clone())
    loss = PreactivationPenaltyDDPGLoss(
        actor,
        critic,
        preactivation_key=(group, "param"),
        preactivation_weight=weight,
        delay_actor=True,
        delay_value=True,
        **teacher,
    )
    loss.set_keys(**group_keys(group))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=0.95)
    return loss, actor, batch


@pytest.mark.parametrize("group", ["leader", "followers"])
def test_penalty_is_the_weighted_mean_square_of_the_pre_tanh_output(group):
    loss, actor, batch = _loss(group, 0.0)
    plain = loss(batch.clone())
    pre = actor[0](batch.select((group, "observation")).clone())[group, "param"]
    expected = pre.square().mean()
    assert torch.allclose(plain["loss_preactivation"], expected)
    loss.preactivation_weight = 0.5
    penalised = loss(batch.clone())
    assert torch.allclose(penalised["loss_actor"], plain["loss_actor"] + 0.5 * expected)
    assert torch.allclose(penalised["loss_value"], plain["loss_value"])
    assert torch.allclose(penalised["loss_preactivation"], expected)


def test_penalty_gradient_equals_a_separate_forward_pass():
    """One forward pass gives the gradient that the loss plus a second actor pass gives."""
    loss, actor, batch = _loss("leader", 0.0)
    pre = actor[0](batch.select(("leader", "observation")).clone())["leader", "param"]
    (loss(batch.clone())["loss_actor"] + 0.3 * pre.square().mean()).backward()
    expected = [p.grad.clone() for p in actor.parameters()]
    actor.zero_grad()
    loss.preactivation_weight = 0.3
    loss(batch.clone())["loss_actor"].backward()
    got = [p.grad for p in actor.parameters()]
    assert all(torch.allclose(g, e, atol=1e-6) for g, e in zip(got, expected, strict=True))
    assert any(g.abs().sum() > 0 for g in got)


@pytest.mark.parametrize("weight", [-0.1, math.nan])
def test_bad_weight_is_rejected(weight):
    with pytest.raises(ValueError, match="preactivation_weight must be >= 0"):
        _loss("leader", weight)


def test_a_key_the_actor_does_not_write_is_rejected():
    env = FormationEnv("paper-3", num_envs=2, seed=0)
    actor, critic = make_actor(env, "leader", NET), make_critic(env, "leader", NET)
    with pytest.raises(ValueError, match="the actor writes no"):
        PreactivationPenaltyDDPGLoss(
            actor, critic, preactivation_key=("leader", "logits"), preactivation_weight=0.1
        )


def test_teacher_term_is_the_weighted_mean_square_of_action_minus_teacher():
    key = ("followers", "teacher_action")
    loss, actor, batch = _loss("followers", 0.0, teacher_key=key)
    batch.set(key, torch.rand(batch.shape[0], 2, 2, generator=torch.Generator().manual_seed(1)))
    plain = loss(batch.clone())
    action = actor(batch.select(("followers", "observation")).clone())["followers", "action"]
    expected = (action - batch[key]).square().mean()
    assert torch.allclose(plain["loss_teacher"], expected)
    loss.teacher_weight = 0.7
    taught = loss(batch.clone())
    assert torch.allclose(taught["loss_actor"], plain["loss_actor"] + 0.7 * expected)
    assert torch.allclose(taught["loss_value"], plain["loss_value"])
    # the gradient pulls the action towards the teacher's
    actor.zero_grad()
    taught["loss_actor"].backward()
    assert any(p.grad.abs().sum() > 0 for p in actor.parameters())


def test_without_a_teacher_key_there_is_no_teacher_term():
    loss, _, batch = _loss("followers", 0.0)
    assert "loss_teacher" not in loss(batch.clone())


@pytest.mark.parametrize(
    "teacher, message",
    [
        ({"teacher_weight": 0.5}, "teacher_weight > 0 needs a teacher_key"),
        ({"teacher_weight": -1.0, "teacher_key": ("followers", "t")}, "teacher_weight must be"),
        ({"teacher_weight": math.nan, "teacher_key": ("followers", "t")}, "teacher_weight must"),
    ],
)
def test_bad_teacher_settings_are_rejected(teacher, message):
    with pytest.raises(ValueError, match=message):
        _loss("followers", 0.0, **teacher)


def test_foreach_soft_update_moves_the_loss_targets_as_soft_update_does():
    fused, _, _ = _loss("followers", 0.0)
    plain, _, _ = _loss("followers", 0.0)
    fast, slow = ForeachSoftUpdate(fused, tau=0.1), SoftUpdate(plain, tau=0.1)
    for loss in (fused, plain):  # the same step of the sources in both
        torch.manual_seed(1)
        with torch.no_grad():
            for p in loss.actor_network_params.values(True, True):
                p.add_(torch.randn_like(p))
            for p in loss.value_network_params.values(True, True):
                p.add_(torch.randn_like(p))
    before = fused.target_actor_network_params.clone()
    for _ in range(3):
        fast.step()
        slow.step()
    targets = ("target_actor_network_params", "target_value_network_params")
    for name in targets:
        for key, value in getattr(plain, name).items(True, True):
            torch.testing.assert_close(getattr(fused, name).get(key), value, rtol=0, atol=0)
    # the targets the loss reads moved, by 1 - 0.9^3 of the way to the sources
    key, moved = next(iter(fused.target_actor_network_params.items(True, True)))
    source = fused.actor_network_params.get(key)
    torch.testing.assert_close(moved, source + 0.9**3 * (before.get(key) - source))
