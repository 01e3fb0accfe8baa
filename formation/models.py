"""Actor and critic builders for the two groups (DDPG, distributed training and execution).

Every network is a :class:`~torchrl.modules.MultiAgentMLP` with ``share_params=True`` and
``centralized=False``: one network per group whose parameters do not depend on the group size,
applied to each vehicle's local observation. A follower actor trained on 2 followers therefore
loads unchanged into a formation of 8 or 80 (:func:`load_policy`).
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict.nn import TensorDictModule, TensorDictSequential
from torch import nn
from torchrl.modules import MultiAgentMLP, TanhModule, ValueOperator

__all__ = [
    "CHECKPOINT_FORMAT",
    "NetworkConfig",
    "make_actor",
    "make_critic",
    "make_policy",
    "load_policy",
    "load_checkpoint",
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
    critic_layer_norm: bool = False
    """A LayerNorm after each hidden layer of the critics (before the activation); the
    actors never have one, so a policy loads the same either way."""


def _mlp(
    n_in: int, n_out: int, n_agents: int, net: NetworkConfig, device, layer_norm: bool = False
) -> MultiAgentMLP:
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
        **(
            {"norm_class": torch.nn.LayerNorm, "norm_kwargs": {"normalized_shape": net.num_cells}}
            if layer_norm
            else {}
        ),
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
        _mlp(n_obs + n_act, 1, n_agents, net, env.device, layer_norm=net.critic_layer_norm),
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


CHECKPOINT_FORMAT = "formation-ddpg/2"
"""Written into every recipe checkpoint. Version 2: the observation blocks are stored feature by
feature (:mod:`formation.observations`); version 1 (formation 0.1) interleaved them, so its
actors would read scrambled observations."""


def load_checkpoint(path: str | Path) -> dict:
    """Loads a recipe checkpoint with ``weights_only=True`` (no pickled code is run).

    Raises:
        FileNotFoundError: no file at ``path``.
        ValueError: the file is not a formation checkpoint, or one of another format version.
    """
    path = Path(path)
    if not path.is_file():
        raise FileNotFoundError(f"no checkpoint at {path}")
    ckpt = torch.load(path, map_location="cpu", weights_only=True)
    if not isinstance(ckpt, Mapping) or "actors" not in ckpt or "network" not in ckpt:
        raise ValueError(f"{path} is not a formation checkpoint (no 'actors'/'network' entries)")
    if ckpt.get("format") != CHECKPOINT_FORMAT:
        raise ValueError(
            f"{path} has checkpoint format {ckpt.get('format')!r}, this version reads "
            f"{CHECKPOINT_FORMAT!r} (formation 0.1 checkpoints order the observations "
            "differently: retrain)"
        )
    return dict(ckpt)


def load_policy(path_or_checkpoint: str | Path | Mapping, env) -> TensorDictSequential:
    """The trained policy of a checkpoint, rebuilt for ``env``'s formation size.

    The shared follower network's parameters do not depend on the number of followers, so the
    same weights drive any formation.
    """
    ckpt = (
        path_or_checkpoint
        if isinstance(path_or_checkpoint, Mapping)
        else load_checkpoint(path_or_checkpoint)
    )
    policy = make_policy(env, NetworkConfig(**ckpt["network"]))
    for group, actor in zip(GROUPS, policy, strict=True):
        actor.load_state_dict(ckpt["actors"][group])
    return policy
