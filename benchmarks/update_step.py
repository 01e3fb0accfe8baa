"""Cost of one gradient update of the DDPG recipe, per group.

    python benchmarks/update_step.py                    # the recipe's defaults, 2 threads
    python benchmarks/update_step.py --threads 1 network.num_cells=128

One update is what the recipe does ``optim.updates_per_batch`` times per group and iteration
(:meth:`formation.training.learner.GroupLearner.gradient_step`): sample a batch from the
group's replay buffer, the DDPG loss (with its pre-tanh and teacher terms), a backward pass, a
clipped fused Adam step for the actor and one for the critic, the soft target update.

The learners are built as the recipe builds them (``recipes/ddpg_formation.py``'s ``build``),
their buffers filled with ``--steps`` env steps of the untrained policy; each number is the
median over ``--rounds`` blocks of ``--block`` updates of both groups, in ms per update of one
group (and of each group alone). The soft target update alone is also timed both ways,
TorchRL's ``SoftUpdate`` (a few Python calls per tensor) against the recipe's
:class:`~formation.training.losses.ForeachSoftUpdate` (one fused ``lerp``), in ms per step of
one group. And an iteration's gradient steps of both groups as the recipe's loop takes them
(:func:`~formation.training.learner.update_groups` on the rollout's batch), the groups one after
the other against side by side on two threads (what the recipe does with two or more torch
threads), in alternating blocks: ms per iteration. Not a test; run it alone.
"""

from __future__ import annotations

import argparse
import importlib.util
import json
import platform
import statistics
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from torchrl.objectives import SoftUpdate

from formation.models import GROUPS
from formation.training.learner import group_threads, update_groups
from formation.training.losses import ForeachSoftUpdate

ROOT = Path(__file__).resolve().parents[1]


def _recipe():
    spec = importlib.util.spec_from_file_location(
        "ddpg_formation", ROOT / "recipes" / "ddpg_formation.py"
    )
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def update_all(learners, seconds: dict[str, float] | None = None) -> None:
    """One gradient step of each group (``seconds``: each group's time added)."""
    for group, learner in learners.items():
        t0 = time.perf_counter()
        learner.gradient_step(learner.buffer.sample())
        if seconds is not None:
            seconds[group] += time.perf_counter() - t0


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=12, help="timed blocks")
    parser.add_argument("--block", type=int, default=20, help="updates of each group per block")
    parser.add_argument("--steps", type=int, default=40, help="env steps of replay data")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("overrides", nargs="*", help="recipe overrides, e.g. buffer.batch_size=512")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    recipe = _recipe()
    with initialize_config_dir(config_dir=str(ROOT / "recipes"), version_base="1.3"):
        cfg = compose("ddpg_formation", list(args.overrides))
    recipe.check_config(cfg)
    torch.manual_seed(cfg.seed)
    env, learners, explore = recipe.build(cfg)
    with torch.no_grad():
        rollout = env.rollout(args.steps, explore, break_when_any_done=False)
    update_groups(learners, rollout, learn=False)  # fills the buffers
    for _ in range(3):  # warm up: lazy buffers, optimiser states
        update_all(learners)
    # the soft updates of both kinds on the same losses (each construction copies the
    # sources into the targets, as the recipe's does)
    softs = {
        kind: [kind(learner.loss, tau=cfg.loss.tau) for learner in learners.values()]
        for kind in (SoftUpdate, ForeachSoftUpdate)
    }
    times, soft_times = [], {kind: [] for kind in softs}
    by_group = {g: [] for g in GROUPS}
    for _ in range(args.rounds):
        seconds = dict.fromkeys(GROUPS, 0.0)
        t0 = time.perf_counter()
        for _ in range(args.block):
            update_all(learners, seconds)
        times.append((time.perf_counter() - t0) / (args.block * len(GROUPS)) * 1e3)
        for g in GROUPS:
            by_group[g].append(seconds[g] / args.block * 1e3)
        for kind, updaters in softs.items():
            t0 = time.perf_counter()
            for _ in range(args.block):
                for updater in updaters:
                    updater.step()
            soft_times[kind].append((time.perf_counter() - t0) / (args.block * len(GROUPS)) * 1e3)
    iteration = {"one_after_the_other": [], "side_by_side": []}
    with group_threads() as pool:  # the recipe's, with two or more threads
        for _ in range(args.rounds):
            for kind, executor in (("one_after_the_other", None), ("side_by_side", pool)):
                t0 = time.perf_counter()
                update_groups(learners, rollout, pool=executor)
                iteration[kind].append((time.perf_counter() - t0) * 1e3)
    result = {
        "ms_per_group_update": round(statistics.median(times), 2),
        "min_ms_per_group_update": round(min(times), 2),
        "ms_per_update_by_group": {g: round(statistics.median(t), 2) for g, t in by_group.items()},
        "ms_per_group_soft_update": {
            kind.__name__: round(statistics.median(t), 3) for kind, t in soft_times.items()
        },
        "ms_per_iteration_updates": {
            k: round(statistics.median(v), 1) for k, v in iteration.items()
        },
        "updates_per_group_and_iteration": cfg.optim.updates_per_batch,
        "batch_size": cfg.buffer.batch_size,
        "num_cells": cfg.network.num_cells,
        "threads": torch.get_num_threads(),
        "torch": torch.__version__,
        "machine": f"{platform.machine()}, {platform.processor() or 'cpu'}",
        "overrides": args.overrides,
    }
    print(json.dumps(result, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
