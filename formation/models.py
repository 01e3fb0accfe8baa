"""Actor and critic builders for the two groups (DDPG, distributed training and execution),
and loading a trained policy from a checkpoint.

Every network is a :class:`~torchrl.modules.MultiAgentMLP` with ``share_params=True`` and
``centralized=False``: one network per group whose parameters do not depend on the group size,
applied to each vehicle's local observation. A follower actor trained on 2 followers therefore
loads unchanged into a formation of 8 or 80 (:func:`load_policy`), as long as the env has the
checkpoint's observation layout (:func:`env_from_checkpoint` builds one).
"""

from __future__ import annotations

import dataclasses
from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MultiAgentMLP, TanhModule, ValueOperator

from formation.checkpoint import (
    CHECKPOINT_FORMAT,
    CheckpointError,
    check_complete,
    load_checkpoint,
)
from formation.config import EnvConfig
from formation.sim.env import FormationEnv
from formation.sim.features import LAYOUT_OPTIONS, layout_record
from formation.tree import Formation

__all__ = [
    "CHECKPOINT_FORMAT",
    "CheckpointError",
    "ObservationLayoutError",
    "NetworkConfig",
    "make_actor",
    "make_critic",
    "make_policy",
    "load_policy",
    "load_checkpoint",
    "checkpoint_env_config",
    "env_from_checkpoint",
    "average_weights",
    "averaging_window_start",
    "GROUPS",
]

GROUPS = ("leader", "followers")

_ACTIVATIONS = {"tanh": nn.Tanh, "relu": nn.ReLU, "elu": nn.ELU}


@dataclass(frozen=True)
class NetworkConfig:
    """Sizes of the actor and critic MLPs (the same shape for both groups)."""

    num_cells: int = 256
    """Hidden units per layer."""
    depth: int = 2
    """Hidden layers."""
    activation: str = "relu"
    """One of tanh, relu, elu."""


def _mlp(n_in: int, n_out: int, n_agents: int, net: NetworkConfig, device) -> MultiAgentMLP:
    if net.activation not in _ACTIVATIONS:
        raise ValueError(
            f"network activation must be one of {sorted(_ACTIVATIONS)}, got {net.activation!r}"
        )
    return MultiAgentMLP(
        n_agent_inputs=n_in,
        n_agent_outputs=n_out,
        n_agents=n_agents,
        centralized=False,
        share_params=True,
        depth=net.depth,
        num_cells=net.num_cells,
        activation_class=_ACTIVATIONS[net.activation],
        device=device,
    )


def _sizes(env, group: str) -> tuple[int, int, int]:
    obs = env.observation_spec[group, "observation"].shape
    act = env.full_action_spec[group, "action"].shape
    return obs[-1], act[-1], obs[-2]


def make_actor(env, group: str, net: NetworkConfig | None = None) -> TensorDictSequential:
    """Deterministic actor of one group: ``(g, "observation") -> (g, "action")`` in [-1, 1].

    Args:
        env: a :class:`~formation.FormationEnv` (or anything with the same specs).
        group: ``"leader"`` or ``"followers"``.
        net: network sizes.
    """
    net = net or NetworkConfig()
    n_obs, n_act, n_agents = _sizes(env, group)
    mlp = _mlp(n_obs, n_act, n_agents, net, env.device)
    return TensorDictSequential(
        TensorDictModule(mlp, in_keys=[(group, "observation")], out_keys=[(group, "param")]),
        TanhModule(in_keys=[(group, "param")], out_keys=[(group, "action")], low=-1.0, high=1.0),
    )


def make_critic(env, group: str, net: NetworkConfig | None = None) -> ValueOperator:
    """Decentralised critic of one group: Q(local observation, own action), per vehicle."""
    net = net or NetworkConfig()
    n_obs, n_act, n_agents = _sizes(env, group)
    return ValueOperator(
        _mlp(n_obs + n_act, 1, n_agents, net, env.device),
        in_keys=[(group, "observation"), (group, "action")],
        out_keys=[(group, "state_action_value")],
    )


def make_policy(env, net: NetworkConfig | None = None) -> TensorDictSequential:
    """Both groups' actors in one module: a TorchRL policy for ``env``."""
    return TensorDictSequential(*(make_actor(env, g, net) for g in GROUPS))


def average_weights(
    snapshots: Sequence[Mapping[str, Mapping[str, torch.Tensor]]],
) -> dict[str, dict[str, torch.Tensor]]:
    """The element-wise mean of several snapshots of both groups' actor weights.

    Args:
        snapshots: one or more ``{group: actor.state_dict()}``, oldest first, all of the same
            networks.

    Returns:
        ``{group: state_dict}``: floating-point entries averaged over the snapshots, any other
        entry taken from the newest. A new dict; the snapshots are not changed.

    Raises:
        ValueError: no snapshot, or snapshots whose groups or entries differ.
    """
    if not snapshots:
        raise ValueError("average_weights needs at least one snapshot")
    newest = snapshots[-1]
    for snap in snapshots:
        if snap.keys() != newest.keys() or any(snap[g].keys() != newest[g].keys() for g in newest):
            raise ValueError("average_weights: the snapshots hold different networks")
    out = {}
    for group, state in newest.items():
        out[group] = {
            key: (
                torch.stack([snap[group][key] for snap in snapshots]).mean(0)
                if value.is_floating_point()
                else value.clone()
            )
            for key, value in state.items()
        }
    return out


def averaging_window_start(frames: int, total_frames: int, fraction: float) -> float:
    """The frame count from which snapshots enter the weight average.

    The window is the last ``fraction`` of the planned training, ``total_frames`` env steps;
    until a run reaches it (or if a time budget stops it before), the start is ``frames``
    itself, so the average is the latest snapshot alone. A run stopped early thus never averages
    in the snapshots of its first frames, taken before the followers hold their slots.

    Args:
        frames: env steps collected so far, when the newest snapshot is taken.
        total_frames: env steps the run is set to collect (the recipe's
            ``collector.total_frames``).
        fraction: share of ``total_frames`` averaged, in [0, 1] (``eval.average_fraction``).

    Returns:
        Snapshots taken at this many frames or later are averaged.
    """
    return min(float(frames), (1.0 - fraction) * total_frames)


# ---------------------------------------------------------------------------------- loading
class ObservationLayoutError(CheckpointError):
    """A checkpoint's actors read another observation layout than the env's (other sensing
    options, so other observation sizes or feature orders)."""


_REMOVED_NETWORK_KEYS = ("critic_layer_norm",)
"""``"network"`` entries of older checkpoints that only shaped the critics: the actors load
the same without them."""


def _source(path_or_checkpoint) -> str:
    if isinstance(path_or_checkpoint, Mapping):
        return "the checkpoint"
    return f"checkpoint {path_or_checkpoint}"


def _as_checkpoint(path_or_checkpoint: str | Path | Mapping) -> Mapping:
    if isinstance(path_or_checkpoint, Mapping):
        check_complete(path_or_checkpoint)
        return path_or_checkpoint
    return load_checkpoint(path_or_checkpoint)


def _network_config(stored: Mapping, source: str) -> NetworkConfig:
    names = {f.name for f in dataclasses.fields(NetworkConfig)}
    kept = {k: v for k, v in stored.items() if k not in _REMOVED_NETWORK_KEYS}
    unknown = sorted(set(kept) - names)
    if unknown:
        raise CheckpointError(f"{source}: unknown network entries {unknown}")
    return NetworkConfig(**kept)


def checkpoint_env_config(path_or_checkpoint: str | Path | Mapping) -> EnvConfig | None:
    """The :class:`~formation.config.EnvConfig` a checkpoint was trained in (its
    ``"env_config"`` entry, nested or the flat dict of formation 0.1), or ``None`` where it
    holds none. Training-only randomisation included: :meth:`EnvConfig.evaluation` turns it
    off."""
    ckpt = _as_checkpoint(path_or_checkpoint)
    stored = ckpt.get("env_config")
    if stored is None:
        return None
    try:
        return EnvConfig.from_dict(stored)
    except (TypeError, ValueError) as err:
        raise CheckpointError(f"{_source(path_or_checkpoint)}: its env_config: {err}") from None


def observation_sizes(actors: Mapping[str, Mapping[str, torch.Tensor]]) -> dict[str, int]:
    """``{group: observation size}`` the actor weights ``{group: state_dict}`` read (the
    input width of each group's first layer)."""
    sizes = {}
    for group in GROUPS:
        first = [v for k, v in actors[group].items() if k.endswith("params.0.weight")]
        if len(first) != 1:
            raise CheckpointError(f"the {group} actor weights have no single first layer")
        sizes[group] = int(first[0].shape[-1])
    return sizes


def _check_layout(ckpt: Mapping, env, source: str) -> None:
    """Raises :class:`ObservationLayoutError` where ``env``'s observations are not laid out as
    the checkpoint's actors read them: its recorded ``observation_layout`` (a checkpoint of
    formation 0.1, which records none, by its env config) against the env's, feature by
    feature, and the actors' input sizes against the env's."""
    trained = observation_sizes(ckpt["actors"])
    sizes = {g: int(env.observation_spec[g, "observation"].shape[-1]) for g in GROUPS}
    stored = checkpoint_env_config(ckpt)
    recorded = ckpt.get("observation_layout")
    if recorded is None and stored is not None:
        recorded = layout_record(stored)
    mine = layout_record(env.config)
    options = []
    if stored is not None:
        for key in LAYOUT_OPTIONS:
            a, b = getattr(stored.sensing, key), getattr(env.config.sensing, key)
            if (a > 0 if key == "slot_error_scale" else a) != (
                b > 0 if key == "slot_error_scale" else b
            ):
                options.append(f"sensing.{key} (checkpoint {a!r}, env {b!r})")
    same_layout = recorded is None or [list(map(list, recorded[g])) for g in GROUPS] == [
        mine[g] for g in GROUPS
    ]
    if trained == sizes and same_layout and not options:
        return
    parts = [
        f"{g} observations of {trained[g]} values in the checkpoint, {sizes[g]} in the env"
        for g in GROUPS
        if trained[g] != sizes[g]
    ]
    if recorded is not None and not same_layout:
        for g in GROUPS:
            theirs = [entry[0] for entry in recorded[g]]
            ours = [entry[0] for entry in mine[g]]
            if theirs != ours:
                parts.append(f"{g} features {theirs} in the checkpoint, {ours} in the env")
    if options:
        parts.append("differing options: " + ", ".join(options))
    raise ObservationLayoutError(
        f"{source} was trained on another observation layout than this env's ("
        + "; ".join(parts)
        + "). Build a matching env with formation.models.env_from_checkpoint(path, "
        "formation=..., num_envs=...), or FormationEnv(..., config=EnvConfig.from_dict("
        "checkpoint['env_config']).evaluation())"
    )


def load_policy(path_or_checkpoint: str | Path | Mapping, env) -> TensorDictSequential:
    """The trained policy of a checkpoint, rebuilt for ``env``'s formation size.

    The shared follower network's parameters do not depend on the number of followers, so the
    same weights drive any formation; the observations must be laid out as in training.

    Args:
        path_or_checkpoint: a checkpoint file, or a checkpoint already loaded (a mapping with
            ``"actors"`` and ``"network"``; ``"env_config"`` optional).
        env: a :class:`~formation.sim.env.FormationEnv` (or anything with its specs and
            ``config``).

    Raises:
        CheckpointError: the file cannot be loaded (:func:`formation.checkpoint.load_checkpoint`).
        ObservationLayoutError: ``env``'s observation layout differs from the checkpoint's
            (the message names the differing options and how to build a matching env).
    """
    ckpt = _as_checkpoint(path_or_checkpoint)
    source = _source(path_or_checkpoint)
    _check_layout(ckpt, env, source)
    policy = make_policy(env, _network_config(ckpt["network"], source))
    for group, actor in zip(GROUPS, policy, strict=True):
        actor.load_state_dict(ckpt["actors"][group])
    return policy


def env_from_checkpoint(
    path_or_checkpoint: str | Path | Mapping,
    formation: Formation | str | Mapping | None = None,
    num_envs: int = 1,
    **kwargs,
) -> FormationEnv:
    """A :class:`~formation.sim.env.FormationEnv` in a checkpoint's evaluation physics: its
    stored config with the training-only randomisation off (the task's defaults where it holds
    none), so that :func:`load_policy` fits it.

    Args:
        path_or_checkpoint: a checkpoint file or a checkpoint already loaded.
        formation: any formation (preset name, file, :class:`~formation.tree.Formation`);
            default the checkpoint's training formation (``"paper-3"`` where it holds none).
        num_envs: formations stepped at once.
        **kwargs: more :class:`~formation.sim.env.FormationEnv` arguments (``obstacles``,
            ``seed``, ``device``, ...) and config overrides (``max_steps=200``,
            ``**{"world.dt": 0.25}``) on top of the checkpoint's.

    Example::

        env = env_from_checkpoint("outputs/run/checkpoint.pt", "paper-9", num_envs=8)
        policy = load_policy("outputs/run/checkpoint.pt", env)
    """
    if "config" in kwargs:
        raise TypeError(
            "env_from_checkpoint takes the config from the checkpoint: give changes as "
            "keyword overrides (max_steps=..., **{'group.key': ...}) instead of config="
        )
    ckpt = _as_checkpoint(path_or_checkpoint)
    config = (checkpoint_env_config(ckpt) or EnvConfig()).evaluation()
    if formation is None:
        formation = ckpt.get("formation") or "paper-3"
    return FormationEnv(formation, num_envs=num_envs, config=config, **kwargs)
