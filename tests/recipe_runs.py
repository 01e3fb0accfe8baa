"""What the recipe tests share: the recipe module loaded once, its composed config, a tiny run
in this process, and the run settings they use."""

from __future__ import annotations

import importlib.util
import os
from pathlib import Path

import torch
from hydra import compose, initialize_config_dir

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "ddpg_formation.py"

TINY = [
    "env.num_envs=4",
    "+env.config.world.max_steps=25",
    "collector.frames_per_batch=40",
    "collector.init_random_frames=40",
    "buffer.batch_size=32",
    "optim.updates_per_batch=2",
    "network.num_cells=16",
    "eval.num_layouts=2",
    "eval.num_layouts_during_training=2",
    "eval.formations=[paper-3]",
    "eval.snapshot_interval_frames=40",
    "logger.progress_bar=false",
    "threads=1",
]
"""4 formations, 40 frames per iteration, 2 updates per group, tiny networks."""

SHORT = [
    *TINY,
    "collector.total_frames=120",
    "eval.interval_frames=0",
    "eval.formations=[]",
    "eval.render=false",
    "checkpoint.interval_frames=0",
    "logger.backend=none",
]
"""A run that trains a few updates and writes a checkpoint, nothing else."""


def _load_recipe():
    spec = importlib.util.spec_from_file_location("ddpg_formation_recipe", RECIPE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


recipe = _load_recipe()
"""``recipes/ddpg_formation.py`` as a module (its ``main``, ``build``, ``collection``, ...)."""


def config(*overrides: str):
    """The recipe's config with ``overrides``, as Hydra composes it for the command line."""
    with initialize_config_dir(config_dir=str(RECIPE.parent), version_base="1.3"):
        return compose("ddpg_formation", overrides=list(overrides))


def run_here(out: Path, *overrides: str) -> dict:
    """The recipe's ``main`` in this process (in the repository root, torch's thread count
    restored after); returns the run's checkpoint."""
    threads, cwd = torch.get_num_threads(), os.getcwd()
    os.chdir(ROOT)
    try:
        recipe.main(config(*overrides, f"output_dir={out}"))
    finally:
        os.chdir(cwd)
        torch.set_num_threads(threads)
    return torch.load(out / "checkpoint.pt", weights_only=True)


def untimed(history: list[dict]) -> list[dict]:
    """The logged rows without their wall-clock times."""
    return [{k: v for k, v in row.items() if k != "time_s"} for row in history]
