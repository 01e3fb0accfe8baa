"""Cost of one gradient update of the DDPG recipe, per group, with and without ``optim.fused``.

    python benchmarks/update_step.py                    # the recipe's defaults, 2 threads
    python benchmarks/update_step.py --threads 1 network.num_cells=128

One update is what the recipe does ``optim.updates_per_batch`` times per group and iteration
(``recipes/ddpg_formation.py``'s ``gradient_step`` and soft update): sample a batch from the
group's replay buffer, the DDPG loss (with its pre-tanh and teacher terms), a backward pass, a
clipped Adam step for the actor and one for the critic, the soft target update.

Both settings of ``optim.fused`` are built from the same seed on the same replay data, and
timed in alternating blocks of ``--block`` updates of both groups (so that a machine whose
speed drifts, as this one's does from minute to minute, drifts for both); each number is the
median over ``--rounds`` blocks, in ms per update of one group. The soft target update alone
is also timed both ways, TorchRL's ``SoftUpdate`` (a few Python calls per tensor) against the
recipe's :class:`~formation.losses.ForeachSoftUpdate` (one fused ``lerp``), in ms per step of
one group. Not a test; run it alone.
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir
from omegaconf import OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.objectives import SoftUpdate

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))
sys.path.insert(0, str(ROOT / "recipes"))

import ddpg_formation as recipe  # noqa: E402

from formation.losses import ForeachSoftUpdate  # noqa: E402
from formation.models import GROUPS, NetworkConfig, make_actor, make_critic  # noqa: E402


def build(cfg, env, rollout):
    """Per group ``(loss, soft update, optimisers, replay buffer)`` as the recipe makes them,
    the buffer holding ``rollout``'s transitions."""
    torch.manual_seed(cfg.seed)
    net = NetworkConfig(**OmegaConf.to_container(cfg.network))
    parts = {}
    for g in GROUPS:
        loss = recipe.make_loss(cfg, g, make_actor(env, g, net), make_critic(env, g, net))
        buffer = TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer.memory_size),
            sampler=RandomSampler(),
            batch_size=cfg.buffer.batch_size,
        )
        buffer.extend(
            recipe.group_batch(rollout, g, g == "followers" and cfg.loss.teacher_weight > 0)
        )
        parts[g] = (
            loss,
            ForeachSoftUpdate(loss, tau=cfg.loss.tau),
            recipe.make_optimizers(cfg, loss),
            buffer,
        )
    return parts


def update_all(cfg, parts) -> None:
    for loss, soft, optims, buffer in parts.values():
        recipe.gradient_step(cfg, loss, optims, buffer.sample())
        soft.step()


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--rounds", type=int, default=12, help="timed blocks per setting")
    parser.add_argument("--block", type=int, default=20, help="updates of each group per block")
    parser.add_argument("--steps", type=int, default=40, help="env steps of replay data")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("overrides", nargs="*", help="recipe overrides, e.g. buffer.batch_size=512")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    with initialize_config_dir(config_dir=str(ROOT / "recipes"), version_base="1.3"):
        cfgs = {
            fused: compose("ddpg_formation", [*args.overrides, f"optim.fused={fused}"])
            for fused in (True, False)
        }
    cfg = cfgs[True]
    recipe.check_config(cfg)
    env = recipe.make_env(cfg, cfg.env.num_envs, cfg.seed)
    net = NetworkConfig(**OmegaConf.to_container(cfg.network))
    torch.manual_seed(cfg.seed)
    policy = TensorDictSequential(*(make_actor(env.base_env, g, net) for g in GROUPS))
    with torch.no_grad():
        rollout = env.rollout(args.steps, policy, break_when_any_done=False)
    runs = {fused: build(c, env.base_env, rollout) for fused, c in cfgs.items()}
    for fused, parts in runs.items():  # warm up: lazy buffers, optimiser states
        for _ in range(3):
            update_all(cfgs[fused], parts)
    times = {fused: [] for fused in runs}
    # the soft updates of both kinds on the same losses (each construction copies the
    # sources into the targets, as the recipe's does)
    softs = {
        kind: [kind(loss, tau=cfg.loss.tau) for loss, *_ in runs[True].values()]
        for kind in (SoftUpdate, ForeachSoftUpdate)
    }
    soft_times = {kind: [] for kind in softs}
    for _ in range(args.rounds):
        for fused, parts in runs.items():
            t0 = time.perf_counter()
            for _ in range(args.block):
                update_all(cfgs[fused], parts)
            times[fused].append((time.perf_counter() - t0) / (args.block * len(GROUPS)) * 1e3)
        for kind, updaters in softs.items():
            t0 = time.perf_counter()
            for _ in range(args.block):
                for updater in updaters:
                    updater.step()
            soft_times[kind].append((time.perf_counter() - t0) / (args.block * len(GROUPS)) * 1e3)
    result = {
        "ms_per_group_update": {
            f"fused={fused}": round(statistics.median(t), 2) for fused, t in times.items()
        },
        "min_ms_per_group_update": {
            f"fused={fused}": round(min(t), 2) for fused, t in times.items()
        },
        "speedup": round(statistics.median(times[False]) / statistics.median(times[True]), 3),
        "ms_per_group_soft_update": {
            kind.__name__: round(statistics.median(t), 3) for kind, t in soft_times.items()
        },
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
