"""formation.teacher: the classical followers' actions beside every observation."""

import pytest
import torch
from tensordict import TensorDict
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import ExplorationType, check_env_specs, set_exploration_type

from formation import LEFT, RIGHT, Follower, Formation, FormationEnv
from formation.controllers import ClassicalController
from formation.teacher import TEACHER_KEY, ClassicalFollowerLabels, TeacherActionMix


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


def test_labels_follow_each_episodes_tree_in_a_mix_env():
    """With mix formations, an env's label is what a controller of that episode's tree alone
    would do there, across auto-resets that redraw the trees; the formation's controller would
    label the chain's second follower otherwise (it follows f1, not the leader)."""
    chain = Formation([Follower("f1", "leader", 20.0, LEFT), Follower("f2", "f1", 20.0, RIGHT)])
    base = FormationEnv("paper-3", num_envs=8, seed=0, mix=[chain], max_steps=40)
    env = TransformedEnv(base, ClassicalFollowerLabels(base))
    alone = [
        ClassicalController(formation=tree, config=base.config, obstacles=lambda: base.obstacles)
        for tree in base.trees
    ]
    gen = torch.Generator().manual_seed(0)
    td = env.reset()
    seen, differs = set(), False
    for _ in range(60):
        td.set(("leader", "action"), torch.rand(8, 1, 1, generator=gen) * 2 - 1)
        td.set(("followers", "action"), torch.rand(8, 2, 2, generator=gen) * 2 - 1)
        _, td = env.step_and_maybe_reset(td)
        tree = base.episode_trees()
        expected = torch.stack([c.follower_actions(td) for c in alone])  # (T, B, N, 2)
        assert torch.equal(td[TEACHER_KEY], expected[tree, torch.arange(8)])
        seen |= set(tree.tolist())
        differs |= bool((expected[0] != expected[1])[tree == 1].any())
    assert seen == {0, 1} and differs


def _actions(batch: int = 400, followers: int = 2) -> TensorDict:
    gen = torch.Generator().manual_seed(1)
    return TensorDict(
        {
            ("followers", "action"): torch.rand(batch, followers, 2, generator=gen) * 2 - 1,
            TEACHER_KEY: torch.rand(batch, followers, 2, generator=gen) * 2 - 1,
        },
        [batch],
    )


def test_teacher_mix_executes_the_teachers_action_for_its_share_of_followers():
    """Under the collector's exploration type a share of the (env, follower) actions become
    the teacher's, whole (both action dimensions), the rest stay the actor's; a deterministic
    policy and a share of 0 pass the actor's action through, the latter without a draw."""
    td = _actions()
    actor, teacher = td["followers", "action"].clone(), td[TEACHER_KEY]
    torch.manual_seed(0)
    with set_exploration_type(ExplorationType.RANDOM):
        out = TeacherActionMix(0.3, 10)(td.clone())["followers", "action"]
    is_teacher = (out == teacher).all(-1)
    assert torch.equal(out[~is_teacher], actor[~is_teacher])
    assert 0.25 < is_teacher.float().mean() < 0.35  # 800 draws of share 0.3
    with set_exploration_type(ExplorationType.DETERMINISTIC):
        assert torch.equal(TeacherActionMix(1.0, 10)(td.clone())["followers", "action"], actor)
    state = torch.get_rng_state()
    with set_exploration_type(ExplorationType.RANDOM):
        assert torch.equal(TeacherActionMix(0.0, 10)(td.clone())["followers", "action"], actor)
    assert torch.equal(torch.get_rng_state(), state)


def test_teacher_mix_share_falls_linearly_to_zero():
    mix = TeacherActionMix(0.5, 4)
    shares = []
    for _ in range(6):
        mix.step(1)
        shares.append(float(mix.share))
    assert shares == pytest.approx([0.375, 0.25, 0.125, 0.0, 0.0, 0.0])


def test_teacher_mix_refuses_bad_arguments():
    with pytest.raises(ValueError, match=r"share_init must lie in \[0, 1\]"):
        TeacherActionMix(1.5, 10)
    with pytest.raises(ValueError, match="annealing_num_steps must be >= 1"):
        TeacherActionMix(0.5, 0)
    td = _actions()
    td.set(TEACHER_KEY, torch.zeros(400, 2, 1))
    with set_exploration_type(ExplorationType.RANDOM), pytest.raises(ValueError, match="shape"):
        TeacherActionMix(0.5, 10)(td)


def test_teacher_mix_in_a_rollout_drives_the_followers_by_the_labels():
    """Between an actor and a noise of sigma 0, as the recipe places it, share 1: every
    follower action of a rollout (torchrl's default exploration type, the collector's) is the
    label of its state."""
    from tensordict.nn import TensorDictModule, TensorDictSequential
    from torchrl.modules import AdditiveGaussianModule

    base, env = _env(num_envs=4)
    zeros = TensorDictModule(
        lambda obs: torch.zeros(*obs.shape[:-1], 2),
        in_keys=[("followers", "observation")],
        out_keys=[("followers", "action")],
    )
    noise = AdditiveGaussianModule(
        spec=base.full_action_spec_unbatched["followers", "action"],
        sigma_init=0.0,
        sigma_end=0.0,
        annealing_num_steps=1,
        action_key=("followers", "action"),
    )
    still = TensorDictModule(
        lambda obs: torch.zeros(*obs.shape[:-1], 1),
        in_keys=[("leader", "observation")],
        out_keys=[("leader", "action")],
    )
    policy = TensorDictSequential(still, zeros, TeacherActionMix(1.0, 10), noise)
    rollout = env.rollout(3, policy, break_when_any_done=False)
    assert torch.equal(rollout["followers", "action"], rollout[TEACHER_KEY])
    assert rollout[TEACHER_KEY].abs().sum() > 0  # not the actor's zeros
