"""An env restored from an episode state continues the same episodes with the same draws."""

import pytest
import torch

from formation import FormationEnv
from formation.sim.episode_state import episode_state, load_episode_state, observe_state

TRAINING = dict(formation_scale_min=0.6, formation_scale_max=2.5, start_jitter=0.5)


def continue_for(env, td, steps, gen):
    out = []
    for _ in range(steps):
        td["leader", "action"] = torch.rand(env.num_envs, 1, 1, generator=gen) * 2 - 1
        td["followers", "action"] = torch.rand(env.num_envs, env.num_followers, 2, generator=gen)
        td, nxt = env.step_and_maybe_reset(td)
        out.append(td["next"].clone())
        td = nxt
    return out


def test_a_restored_env_continues_the_same_episodes():
    env = FormationEnv("paper-3", num_envs=6, seed=0, follower_only_obstacles=2, **TRAINING)
    gen = torch.Generator().manual_seed(1)
    td = env.reset()
    continue_for(env, td, 30, gen)  # partial resets happen along the way
    saved, gen_state = episode_state(env), gen.get_state()
    carried = observe_state(env)
    first = continue_for(env, carried.clone(), 60, gen)
    other = FormationEnv("paper-3", num_envs=6, seed=9, follower_only_obstacles=2, **TRAINING)
    other.reset()
    load_episode_state(other, saved)
    assert (observe_state(other) == carried).all()
    gen.set_state(gen_state)
    second = continue_for(other, observe_state(other), 60, gen)
    assert all((a == b).all() for a, b in zip(first, second, strict=True))
    assert any(bool(a["done"].any()) for a in first)  # the comparison crossed episode ends


def test_a_state_of_another_formation_is_refused():
    saved = episode_state(FormationEnv("paper-3", num_envs=2))
    with pytest.raises(ValueError, match="same formation and num_envs"):
        load_episode_state(FormationEnv("paper-5", num_envs=2), saved)
    with pytest.raises(ValueError, match="no 'generator'"):
        load_episode_state(
            FormationEnv("paper-3", num_envs=2),
            {k: v for k, v in saved.items() if k != "generator"},
        )
