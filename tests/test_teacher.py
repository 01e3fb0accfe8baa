"""formation.training.teacher: the classical followers' actions beside every observation."""

import torch
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import check_env_specs

from formation import FormationEnv
from formation.control.classical import ClassicalController
from formation.training.teacher import TEACHER_KEY, ClassicalFollowerLabels


def _env(num_envs: int = 6, **config):
    base = FormationEnv("paper-3", num_envs=num_envs, seed=0, **config)
    return base, TransformedEnv(base, ClassicalFollowerLabels(base))


def test_specs_hold_the_label():
    base, env = _env()
    check_env_specs(env)
    assert env.observation_spec[TEACHER_KEY].shape == (6, 2, 2)


def test_labels_are_the_classical_followers_actions_across_partial_resets():
    """Random actions crash some envs while others drive on: every env's label, after a step,
    an auto-reset of some envs, and a full reset, is the classical followers' action in that
    env's state, with that env's own obstacles."""
    base, env = _env(max_steps=40)
    controller = ClassicalController(base)  # another instance: its own buffers
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    assert torch.equal(td[TEACHER_KEY], controller.follower_actions(td))
    partial = 0
    for _ in range(60):
        td.set(("leader", "action"), torch.rand(6, 1, 1, generator=gen) * 2 - 1)
        td.set(("followers", "action"), torch.rand(6, 2, 2, generator=gen) * 2 - 1)
        out, td = env.step_and_maybe_reset(td)
        done = out["next", "done"].view(-1)
        partial += int(done.any() and not done.all())
        labels = td[TEACHER_KEY]
        assert torch.equal(labels, controller.follower_actions(td))
        assert torch.equal(out["next", TEACHER_KEY], controller.follower_actions(out["next"]))
        assert labels.abs().max() <= 1.0
    assert partial > 0, "no partial reset happened: the test proves nothing about them"
