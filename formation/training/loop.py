"""The recipe's training loop: collect, learn, snapshot, validate, checkpoint, until the frames
or the time budget run out.

:func:`train` runs it on the pieces the recipe builds (the env, the exploration policy, the
learners of :mod:`formation.training.learner`, a :class:`~formation.training.checkpointing.
TrainState`); :func:`validate` is the deterministic policy's check on the validation layouts
that picks ``best.pt``.
"""

from __future__ import annotations

import time
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass
from pathlib import Path

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictSequential
from torchrl.collectors import BaseCollector, Collector
from torchrl.envs import TransformedEnv

from formation.config import EnvConfig
from formation.evaluation.harness import evaluate
from formation.models import GROUPS
from formation.sim.events import Event
from formation.training.budget import RunBudget
from formation.training.checkpointing import TrainState, continue_collection
from formation.training.collectors import update_weights
from formation.training.learner import GroupLearner, group_threads, update_groups

__all__ = ["Schedule", "train", "validate", "episode_scalars"]


@dataclass(frozen=True)
class Schedule:
    """When the loop does what, in env steps (frames).

    Attributes:
        total_frames: the run's frames (a resumed run's included).
        frames_per_batch: frames per collector iteration, all envs together.
        init_random_frames: the first frames, collected with uniform random actions and no
            gradient steps.
        eval_interval_frames: a validation every this many frames (0: never).
        snapshot_interval_frames: a snapshot of the actor weights every this many frames, when
            ``average_fraction > 0``.
        average_fraction: the share of ``total_frames`` whose snapshots are averaged (0: the
            current weights are deployed).
        checkpoint_interval_frames: ``checkpoint.pt`` every this many frames (0: only at the
            end, by the caller).
    """

    total_frames: int
    frames_per_batch: int
    init_random_frames: int
    eval_interval_frames: int
    snapshot_interval_frames: int
    average_fraction: float
    checkpoint_interval_frames: int


def _next(frames: int, every: int) -> int | None:
    """The first multiple of ``every`` after ``frames`` (None when ``every`` is 0)."""
    return (frames // every + 1) * every if every else None


def validate(
    actors: Mapping,
    *,
    network: Mapping,
    formations: Sequence[str],
    config: EnvConfig,
    num_layouts: int,
    error_weight: float,
    device: str = "cpu",
) -> dict:
    """The deterministic policy with the actor weights ``actors`` (``{group: state_dict}``) on
    ``num_layouts`` validation layouts (never the evaluation bank) of each of ``formations``.

    Args:
        actors: the weights, rebuilt for each formation's size with ``network``.
        network: the actors' sizes (``formation.models.NetworkConfig`` fields).
        formations: the training formation first, then the selection formations.
        config: the training physics.
        num_layouts: validation layouts per formation.
        error_weight: the score's weight of the settled slot error.
        device: the torch device.

    Returns:
        ``success`` and ``settled_error`` (a share of d, at most 1) on the first formation,
        ``selection_success`` and ``selection_settled_error`` per formation, and ``score``:
        success minus ``error_weight`` times settled error, averaged over the formations.
    """
    weights = {"actors": actors, "network": dict(network)}
    scores, results = [], {}
    # Rebuilding networks draws initial weights: fork the RNG, so that the training's random
    # stream is the same with or without selection formations.
    with torch.random.fork_rng(devices=[]):
        for name in formations:
            result = evaluate(
                weights,
                name,
                config=config,
                num_layouts=num_layouts,
                layouts="validation",
                device=device,
            )
            settled = result["formation_error"]["overall"]["settled_rel"]
            settled = 1.0 if settled is None else min(1.0, settled)
            results[name] = (result["success_rate"], settled)
            scores.append(result["success_rate"] - error_weight * settled)
    success, settled = results[formations[0]]
    return {
        "success": success,
        "settled_error": settled,
        "selection_success": {name: s for name, (s, _) in results.items()},
        "selection_settled_error": {name: e for name, (_, e) in results.items()},
        "score": sum(scores) / len(scores),
    }


def episode_scalars(batch: TensorDictBase) -> dict[str, float]:
    """The learning curves' scalars of one collected batch: each group's mean reward terms
    per step, and, when episodes ended, their mean return, success rate and count."""
    nxt = batch["next"]
    done = nxt["done"].squeeze(-1)
    any_done = bool(done.any())
    row = {}
    for g in GROUPS:
        for term, value in nxt[g, "reward_terms"].items():
            row[f"train/{g}/{term}"] = float(value.mean())
        if any_done:
            row[f"train/{g}/return"] = float(nxt[g, "episode_reward"][done].mean())
    if any_done:
        row["train/success"] = float((nxt["event"].squeeze(-1)[done] == Event.GOAL).float().mean())
        row["train/episodes"] = int(done.sum())
    return row


def train(
    env: TransformedEnv,
    explore: TensorDictSequential,
    learners: Mapping[str, GroupLearner],
    state: TrainState,
    schedule: Schedule,
    budget: RunBudget,
    *,
    validation: Callable[[dict], dict],
    save: Callable[[str], Path],
    device: str = "cpu",
    logger=None,
    progress=None,
    make_collector: Callable[..., BaseCollector] | None = None,
    parallel_groups: bool = False,
) -> dict:
    """Trains until ``schedule.total_frames`` or until ``budget`` is exhausted.

    Args:
        env: the training env.
        explore: the exploration policy the collector runs.
        learners: both groups' learners.
        state: the run's progress, updated in place (a resumed run's continues).
        schedule: when to validate, snapshot and checkpoint.
        budget: decides after each iteration whether another one fits.
        validation: ``validation(actors) -> result`` (:func:`validate` with its options
            bound).
        save: ``save(file_name, collector)`` writes a checkpoint of the current state in the run
            folder
            (``"best.pt"`` at a validation with the best score so far, ``"checkpoint.pt"``
            every ``checkpoint_interval_frames``).
        device: the collector's device.
        logger: a TorchRL logger, or None.
        progress: a tqdm bar, or None.
        make_collector: ``make_collector(total_frames=, init_random_frames=, iteration=)``
            builds the collector of the frames left (:func:`~formation.training.collectors.
            make_collector` with its options bound); None: one in-process ``Collector`` on
            ``env``.

    Returns:
        The timing: training seconds, frames/s, gradient updates/s and their count in this
        process (a resume's earlier updates excluded), and the budget's summary.
    """
    every = schedule
    next_eval = _next(state.frames, every.eval_interval_frames)
    next_snapshot = (
        _next(state.frames, every.snapshot_interval_frames) if every.average_fraction > 0 else None
    )
    next_ckpt = _next(state.frames, every.checkpoint_interval_frames)
    remaining = {
        "total_frames": every.total_frames - state.frames,
        "init_random_frames": max(0, every.init_random_frames - state.frames),
    }
    if make_collector is None:
        collector = Collector(
            env,
            explore,
            frames_per_batch=every.frames_per_batch,
            device=device,
            auto_register_policy_transforms=False,
            **remaining,
        )
    else:
        collector = make_collector(iteration=state.iteration, **remaining)
    continue_collection(collector, env, state)
    start = time.perf_counter() - state.train_time_s
    t_updates, n_updates = 0.0, 0  # this process's gradient steps
    t_validation = 0.0  # the last validation's seconds
    mark = time.perf_counter()  # an iteration's usual work (collection, updates) since here
    with group_threads(parallel_groups) as pool:
        for batch in collector:
            state.iteration += 1
            state.frames += batch.numel()
            row = {"frames": state.frames, "iteration": state.iteration, **episode_scalars(batch)}

            t0 = time.perf_counter()
            learn = state.frames >= every.init_random_frames
            row.update(update_groups(learners, batch, learn=learn, pool=pool))
            n_updates += sum(learners[g].updates_per_batch for g in GROUPS) if learn else 0
            t_updates += time.perf_counter() - t0
            update_weights(collector, explore)
            if learn:  # an iteration with gradient steps
                budget.iteration(time.perf_counter() - mark)
            state.train_time_s = time.perf_counter() - start
            row["time_s"] = state.train_time_s

            if next_snapshot is not None and state.frames >= next_snapshot:
                next_snapshot += every.snapshot_interval_frames
                state.add_snapshot(learners, every.total_frames, every.average_fraction)
            if next_eval is not None and state.frames >= next_eval:
                next_eval += every.eval_interval_frames
                t0 = time.perf_counter()
                result = validation(state.deployed(learners))
                t_validation = time.perf_counter() - t0
                state.evals.append({"frames": state.frames, "time_s": state.train_time_s, **result})
                row["eval/success"] = result["success"]
                row["eval/settled_error"] = result["settled_error"]
                if result["score"] >= max(e["score"] for e in state.evals):
                    save("best.pt", collector)
            state.history.append(row)
            if logger is not None:
                for key, value in row.items():
                    if key not in ("frames", "iteration"):
                        logger.log_scalar(key, value, step=state.frames)
            if progress is not None:
                progress.update(batch.numel())
                progress.set_postfix(
                    ret=f"{row.get('train/leader/return', float('nan')):.1f}",
                    succ=f"{row.get('train/success', float('nan')):.2f}",
                    eval=f"{state.evals[-1]['success']:.2f}" if state.evals else "-",
                )
            if next_ckpt is not None and state.frames >= next_ckpt:
                next_ckpt += every.checkpoint_interval_frames
                save("checkpoint.pt", collector)
            validates_next = next_eval is not None and (
                state.frames + every.frames_per_batch >= next_eval
            )
            if budget.exhausted(t_validation if validates_next else 0.0):
                break
            mark = time.perf_counter()
    collector.shutdown()
    return {
        "train_time_s": state.train_time_s,
        "frames_per_s": state.frames / max(state.train_time_s, 1e-9),
        "updates_per_s": n_updates / max(t_updates, 1e-9),
        "gradient_updates": n_updates,
        "budget": budget.summary(),
    }
