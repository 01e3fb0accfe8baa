"""What drives an evaluation: a policy spec resolved against an env, a leader/follower swap, the
labels of the result tables, and the physics a checkpoint was trained in."""

from __future__ import annotations

from collections.abc import Mapping
from pathlib import Path

from formation.config import EnvConfig
from formation.control.classical import ClassicalController
from formation.models import checkpoint_env_config, load_policy
from formation.sim.env import FormationEnv
from formation.tree import PRESETS, Formation

__all__ = [
    "resolve_policy",
    "LeaderSwap",
    "policy_label",
    "formation_label",
    "spec_env_config",
]


def _is_checkpoint(spec) -> bool:
    return isinstance(spec, Mapping) and "actors" in spec and "network" in spec


def resolve_policy(spec, env: FormationEnv):
    """A policy for ``env`` from a spec.

    Args:
        spec: ``"classical"`` (a :class:`~formation.control.classical.ClassicalController`
            built on ``env``, so that it reads ``env``'s obstacles); a path (``str`` or
            ``Path``) to a recipe checkpoint (``.pt``), loaded with
            :func:`formation.models.load_policy` for ``env``'s formation size; a checkpoint
            already loaded (a mapping with ``"actors"`` and ``"network"``), likewise; or a
            policy module (any callable ``td -> td``), returned as it is.
        env: the :class:`~formation.sim.env.FormationEnv` the policy will drive.

    Raises:
        formation.checkpoint.CheckpointError: a checkpoint that cannot be loaded (no file, not
            a checkpoint, ...) or whose observation layout differs from ``env``'s.
        ValueError: a string that is neither ``"classical"`` nor a checkpoint path.
        TypeError: anything else that is not callable.
    """
    if isinstance(spec, str | Path):
        text = str(spec)
        if text == "classical":
            return ClassicalController(env)
        path = Path(text)
        if path.suffix in (".pt", ".pth") or path.exists():
            return load_policy(path, env)
        raise ValueError(f"unknown policy {text!r}: expected 'classical' or a .pt checkpoint path")
    if _is_checkpoint(spec):
        return load_policy(spec, env)
    if not callable(spec):
        raise TypeError(
            f"a policy must be 'classical', a checkpoint path or a module, got {spec!r}"
        )
    return spec


class LeaderSwap:
    """A policy whose leader action comes from one policy and follower actions from another.

    For diagnosis: ``LeaderSwap(leader=classical, followers=ddpg)`` measures a learned follower
    policy behind a smooth, obstacle-aware leader, apart from what its own leader does.
    """

    def __init__(self, leader, followers) -> None:
        self.leader, self.followers = leader, followers

    def __call__(self, tensordict):
        action = self.leader(tensordict.clone()).get(("leader", "action"))
        tensordict = self.followers(tensordict)
        tensordict.set(("leader", "action"), action)
        return tensordict


def policy_label(spec) -> str:
    """The table label of a policy spec: ``"classical"``, a checkpoint's file stem, or the
    policy's class name."""
    if isinstance(spec, str | Path):
        text = str(spec)
        return text if text == "classical" else Path(text).stem
    return type(spec).__name__


def formation_label(formation) -> str:
    """The table label of a formation: a preset's name, a file's stem, or ``custom-<n>``."""
    if isinstance(formation, str | Path):
        text = str(formation)
        return text if text in PRESETS else Path(text).stem
    if isinstance(formation, Formation):
        return f"custom-{formation.num_vehicles}"
    return "custom"


def spec_env_config(spec) -> EnvConfig | None:
    """The env config a policy spec was trained in: the ``"env_config"`` of a checkpoint (a
    path or one already loaded) that holds one; ``None`` for any other spec.

    Raises:
        formation.checkpoint.CheckpointError: a checkpoint path that cannot be loaded.
    """
    if _is_checkpoint(spec):
        return checkpoint_env_config(spec)
    if isinstance(spec, str | Path) and str(spec) != "classical":
        path = Path(spec)
        if path.suffix in (".pt", ".pth") or path.exists():
            return checkpoint_env_config(path)
    return None
