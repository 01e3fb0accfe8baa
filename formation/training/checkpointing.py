"""Where a training run stands (:class:`TrainState`), and its checkpoints.

A recipe checkpoint (``formation.models.CHECKPOINT_FORMAT``) holds what evaluation needs (the
deployed actor weights, the network sizes, the formation, the physics as
``EnvConfig.to_dict()``, the observation layout) and what a resume needs (the losses with their
target networks, the optimisers, the noise, the replay buffers, the counters, the logs, the
weight snapshots and both random states). With one in-process collector it also holds the
running episodes (:mod:`formation.sim.episode_state`) and the observation the collector carries
into its next step, so that a resumed run continues exactly as the uninterrupted one would.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch
from tensordict import TensorDict
from torchrl.collectors import BaseCollector, Collector

from formation.checkpoint import save_atomic
from formation.models import (
    CHECKPOINT_FORMAT,
    GROUPS,
    average_weights,
    averaging_window_start,
    load_checkpoint,
)
from formation.sim.env import FormationEnv
from formation.sim.episode_state import episode_state, load_episode_state
from formation.sim.features import layout_record
from formation.training.learner import GroupLearner

__all__ = [
    "TrainState",
    "save_checkpoint",
    "resume",
    "continue_collection",
    "buffer_state",
    "load_buffer_state",
]


@dataclass
class TrainState:
    """A run's progress.

    Attributes:
        frames: env steps collected so far.
        iteration: collector iterations so far.
        train_time_s: training wall clock so far (a resumed run's earlier time included), s.
        history: one row of logged scalars per iteration (``frames``, ``iteration``, ...).
        evals: one row per validation (``frames``, ``time_s``, ``success``, ``score``, ...).
        snapshots: ``{"frames", "actors"}`` of the actor weights in the averaging window,
            oldest first.
        averaged: their mean ``{group: state_dict}`` (None before the first snapshot).
    """

    frames: int = 0
    iteration: int = 0
    train_time_s: float = 0.0
    history: list[dict] = field(default_factory=list)
    evals: list[dict] = field(default_factory=list)
    snapshots: list[dict] = field(default_factory=list)
    averaged: dict | None = None
    continuation: dict | None = None
    """A resumed run's episodes, carried observation and torch random state, until the
    collector takes them over (:func:`continue_collection`)."""

    def deployed(self, learners: Mapping[str, GroupLearner]) -> dict:
        """The actor weights that checkpoints deploy and validations measure: the snapshots'
        mean, or the current weights before the first snapshot."""
        return self.averaged or {g: learners[g].actor.state_dict() for g in GROUPS}

    def add_snapshot(
        self, learners: Mapping[str, GroupLearner], total_frames: int, average_fraction: float
    ) -> None:
        """Snapshots the current actor weights, drops those before the averaging window
        (:func:`formation.models.averaging_window_start`) and averages the rest."""
        weights = {
            g: {k: v.clone() for k, v in learners[g].actor.state_dict().items()} for g in GROUPS
        }
        oldest = averaging_window_start(self.frames, total_frames, average_fraction)
        self.snapshots = [
            s
            for s in [*self.snapshots, {"frames": self.frames, "actors": weights}]
            if s["frames"] >= oldest
        ]
        self.averaged = average_weights([s["actors"] for s in self.snapshots])


def save_checkpoint(
    path: str | Path,
    state: TrainState,
    learners: Mapping[str, GroupLearner],
    env: FormationEnv,
    *,
    recipe_config: Mapping,
    network: Mapping,
    collector: BaseCollector | None = None,
) -> Path:
    """Writes the run's checkpoint atomically.

    Args:
        path: the file.
        state: the run's progress.
        learners: both groups' learners.
        env: the training env (its formation, physics and generator).
        recipe_config: the recipe's resolved config, stored for the record.
        network: the actors' sizes (``formation.models.NetworkConfig`` fields).
        collector: the run's collector; an in-process one adds the running episodes and its
            carried observation.

    Returns:
        ``path``.
    """
    states = {g: learners[g].state_dict() for g in GROUPS}  # what resume() loads back
    continuation = None
    if isinstance(collector, Collector):
        continuation = {
            "episode": episode_state(env),
            # TorchRL keeps the observation of the next step in the collector's carrier and
            # has no public accessor for it
            "carrier": collector._carrier.to_dict(),
        }
    return save_atomic(
        {
            "format": CHECKPOINT_FORMAT,
            "config": dict(recipe_config),
            "formation": env.formation.to_dict(),
            "env_config": env.config.to_dict(),
            "observation_layout": layout_record(env.config),
            "network": dict(network),
            "actors": state.deployed(learners),
            "snapshots": state.snapshots,
            **{
                entry: {g: states[g][part] for g in GROUPS}
                for entry, part in (
                    ("losses", "loss"),
                    ("optimizers", "optimizers"),
                    ("sigma", "sigma"),
                )
            },
            "counters": {
                "frames": state.frames,
                "iteration": state.iteration,
                "train_time_s": state.train_time_s,
            },
            "history": state.history,
            "evals": state.evals,
            "rng": {"torch": torch.get_rng_state(), "env": env.generator.get_state()},
            "buffers": {g: buffer_state(learners[g].buffer) for g in GROUPS},
            "continuation": continuation,
        },
        path,
    )


def buffer_state(buffer) -> dict:
    """``buffer.state_dict()`` with only the stored transitions: a lazily allocated storage
    holds its whole capacity from the first write, and the rows past its length are unused."""
    state = buffer.state_dict()
    storage = state["_storage"]
    rows, capacity = storage["_len"], buffer.storage.max_size
    cut = [k for k, v in storage["_storage"].items() if _rows_of(v) == capacity]
    if rows < capacity:
        for key in cut:
            storage["_storage"][key] = storage["_storage"][key][:rows].clone()
    state["cut_to_rows"] = cut if rows < capacity else []
    return state


def load_buffer_state(buffer, state: Mapping) -> None:
    """Restores :func:`buffer_state`'s output into ``buffer`` (of the same capacity)."""
    state = dict(state)
    cut = state.pop("cut_to_rows", [])
    tensors = state["_storage"]["_storage"]  # its metadata (the batch size) must stay
    capacity = buffer.storage.max_size
    for key in cut:
        rows = tensors[key]
        tensors[key] = torch.cat((rows, rows.new_zeros((capacity - len(rows), *rows.shape[1:]))))
    buffer.load_state_dict(state)


def _rows_of(value) -> int | None:
    return value.shape[0] if isinstance(value, torch.Tensor) and value.ndim else None


def resume(
    path: str | Path,
    learners: Mapping[str, GroupLearner],
    env: FormationEnv,
    average_fraction: float,
) -> TrainState:
    """Restores a run from its checkpoint: the learners in place, torch's and ``env``'s random
    states and steps taken, and the progress it returns (without snapshots when
    ``average_fraction`` is 0)."""
    ckpt = load_checkpoint(path)
    for g in GROUPS:
        learners[g].load_state_dict(
            {
                "loss": ckpt["losses"][g],
                "optimizers": ckpt["optimizers"][g],
                "sigma": ckpt["sigma"][g],
            }
        )
    counters = ckpt["counters"]
    state = TrainState(
        frames=counters["frames"],
        iteration=counters["iteration"],
        train_time_s=counters["train_time_s"],
        history=ckpt["history"],
        evals=ckpt["evals"],
    )
    if average_fraction > 0 and ckpt.get("snapshots"):
        state.snapshots = ckpt["snapshots"]
        state.averaged = average_weights([s["actors"] for s in state.snapshots])
    if "buffers" in ckpt:  # checkpoints before 0.2 hold none: the buffers refill
        for g in GROUPS:
            load_buffer_state(learners[g].buffer, ckpt["buffers"][g])
    if ckpt.get("continuation") is not None:
        state.continuation = {**ckpt["continuation"], "torch_rng": ckpt["rng"]["torch"]}
    torch.set_rng_state(ckpt["rng"]["torch"])
    env.generator.set_state(ckpt["rng"]["env"])
    env.steps_taken = state.frames // env.num_envs  # where the training noise's fade stands
    return state


def continue_collection(collector: BaseCollector, env, state: TrainState) -> bool:
    """Hands a resumed run's episodes to its new ``collector``: ``env`` (the training env, its
    base env a :class:`~formation.sim.env.FormationEnv`) continues the checkpoint's episodes,
    the collector carries the checkpoint's observation, and torch's random state is the
    checkpoint's again (building the collector may have drawn from it). Returns whether it
    did; only one in-process collector can (worker processes restart their episodes)."""
    saved, state.continuation = state.continuation, None
    if saved is None or not isinstance(collector, Collector):
        return False
    base = getattr(env, "base_env", env)
    load_episode_state(base, saved["episode"])
    carrier = collector._carrier  # see save_checkpoint
    saved_carrier = TensorDict(saved["carrier"])
    missing = set(carrier.keys(True, True)) - set(saved_carrier.keys(True, True))
    if missing:
        raise ValueError(
            f"the checkpoint's carried observation lacks {sorted(map(str, missing))}: it was "
            "written by another version of the recipe"
        )
    for key, value in saved_carrier.items(True, True):  # the last actions included
        carrier.set(key, value.to(carrier.device) if carrier.device else value)
    torch.set_rng_state(saved["torch_rng"])
    return True
