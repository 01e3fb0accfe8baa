"""The running episodes of a :class:`~formation.sim.env.FormationEnv`, as plain tensors.

What a checkpoint needs to continue a run exactly where it stopped: every vehicle's state, the
episode's formation and obstacles in every env, and the env's generator. Restoring them into an
env built with the same formation, config and batch size continues the same episodes with the
same random stream.

Example:
    >>> from formation import FormationEnv
    >>> env = FormationEnv("paper-3", num_envs=2, seed=0)
    >>> td = env.rand_step(env.reset())
    >>> saved = episode_state(env)
    >>> other = FormationEnv("paper-3", num_envs=2, seed=5)
    >>> load_episode_state(other, saved)
    >>> bool((observe_state(other) == observe_state(env)).all())
    True
"""

from __future__ import annotations

from collections.abc import Mapping

import torch
from tensordict import TensorDictBase

__all__ = ["episode_state", "load_episode_state", "observe_state", "STATE_TENSORS"]

STATE_TENSORS = (
    "position",
    "heading",
    "speed",
    "turn_rate",
    "step_count",
    "obstacles",
    "follower_only_contact",
    "_slot_distance",
    "_slot_bearing",
    "_half_width",
    "_radius",
    "_starts",
)
"""The env's tensors that change from episode to episode or step to step (the turn ranges
follow from ``_radius``); with disturbances also those of its ``_faults`` and ``_delay``
(``STATE`` of :class:`~formation.sim.disturbances.Faults` and
:class:`~formation.sim.disturbances.ActuationDelay`), saved as ``"_faults.<name>"``."""


def _holders(env) -> dict[str, object]:
    """``{prefix: object}``: the env and its disturbance states, each with the names it saves."""
    out = {"": (env, STATE_TENSORS)}
    for attr in ("_faults", "_delay"):
        part = getattr(env, attr, None)
        if part is not None:
            out[attr + "."] = (part, part.STATE)
    return out


def _tensors(env):
    """``(key, holder, attribute)`` of every saved tensor of ``env``."""
    return [
        (prefix + name, holder, name)
        for prefix, (holder, names) in _holders(env).items()
        for name in names
    ]


def episode_state(env) -> dict[str, torch.Tensor]:
    """Copies of ``env``'s running state (:data:`STATE_TENSORS`, on the CPU) and its
    generator's state (``"generator"``)."""
    state = {key: getattr(h, name).detach().cpu().clone() for key, h, name in _tensors(env)}
    state["generator"] = env.generator.get_state()
    return state


def load_episode_state(env, state: Mapping[str, torch.Tensor]) -> None:
    """Continues the episodes of ``state`` (:func:`episode_state`) in ``env``.

    Raises:
        ValueError: ``state`` lacks a tensor, or one has another shape than ``env``'s (another
            formation or batch size).
    """
    tensors = _tensors(env)
    for key in (*(k for k, _, _ in tensors), "generator"):
        if key not in state:
            raise ValueError(
                f"the episode state has no {key!r} (saved from an env of another config?)"
            )
    for key, holder, name in tensors:
        mine, theirs = getattr(holder, name), state[key]
        if tuple(mine.shape) != tuple(theirs.shape):
            raise ValueError(
                f"the episode state's {key!r} has shape {tuple(theirs.shape)}, this env's "
                f"{tuple(mine.shape)}: restore it into an env of the same formation and num_envs"
            )
    for key, holder, name in tensors:
        value = state[key].to(device=env.device, dtype=getattr(holder, name).dtype)
        setattr(holder, name, value)
    env._set_turn_range()
    env.generator.set_state(state["generator"])


def observe_state(env) -> TensorDictBase:
    """The observation of ``env``'s current state, as a reset returns it (no rewards, no
    event): what a collector carries into its next step."""
    zeros = torch.zeros(env.num_envs, env.num_vehicles, dtype=torch.int64, device=env.device)
    return env._observe(zeros, zeros[:, 0], terms=None)
