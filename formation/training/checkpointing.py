"""Where a training run stands (:class:`TrainState`), and its checkpoints.

A recipe checkpoint (``formation.models.CHECKPOINT_FORMAT``) holds what evaluation needs (the
deployed actor weights, the network sizes, the formation, the physics as
``EnvConfig.to_dict()``) and what a resume needs (the losses with their target networks, the
optimisers, the noise, the counters, the logs, the weight snapshots and both random states).
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass, field
from pathlib import Path

import torch

from formation.checkpoint import save_atomic
from formation.models import (
    CHECKPOINT_FORMAT,
    GROUPS,
    average_weights,
    averaging_window_start,
    load_checkpoint,
)
from formation.sim.env import FormationEnv
from formation.sim.features import layout_record
from formation.training.learner import GroupLearner

__all__ = ["TrainState", "save_checkpoint", "resume"]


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
            g: {k: v.detach().clone() for k, v in learners[g].actor.state_dict().items()}
            for g in GROUPS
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
) -> Path:
    """Writes the run's checkpoint atomically.

    Args:
        path: the file.
        state: the run's progress.
        learners: both groups' learners.
        env: the training env (its formation, physics and generator).
        recipe_config: the recipe's resolved config, stored for the record.
        network: the actors' sizes (``formation.models.NetworkConfig`` fields).

    Returns:
        ``path``.
    """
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
            "losses": {g: learners[g].loss.state_dict() for g in GROUPS},
            "optimizers": {
                g: {k: o.state_dict() for k, o in learners[g].optimizers.items()} for g in GROUPS
            },
            "sigma": {g: learners[g].noise.sigma.detach().clone() for g in GROUPS},
            "counters": {
                "frames": state.frames,
                "iteration": state.iteration,
                "train_time_s": state.train_time_s,
            },
            "history": state.history,
            "evals": state.evals,
            "rng": {"torch": torch.get_rng_state(), "env": env.generator.get_state()},
        },
        path,
    )


def resume(
    path: str | Path,
    learners: Mapping[str, GroupLearner],
    env: FormationEnv,
    average_fraction: float,
) -> TrainState:
    """Restores a run from its checkpoint: the learners in place, torch's and ``env``'s random
    states, and the progress it returns (without snapshots when ``average_fraction`` is 0)."""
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
    torch.set_rng_state(ckpt["rng"]["torch"])
    env.generator.set_state(ckpt["rng"]["env"])
    return state
