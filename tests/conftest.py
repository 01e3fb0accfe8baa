"""Fixtures shared by several test modules."""

import os
import subprocess
import sys
from dataclasses import asdict
from pathlib import Path

import pytest
import torch

from formation import EnvConfig, FormationEnv
from formation.checkpoint import CHECKPOINT_FORMAT, save_atomic
from formation.models import GROUPS, NetworkConfig, make_policy

_RECIPE_SENSING = {
    "slot_error_scale": 2.0,
    "leader_sees_half_width": True,
    "leader_sees_turn_range": True,
    "leader_sees_turn_rate": True,
    "follower_sees_turn_rate": True,
}


@pytest.fixture
def recipe_sensing() -> EnvConfig:
    """The task's config with the observation options the recipe trains with (observations of
    22 and 32 values instead of 19 and 29)."""
    return EnvConfig().replace(sensing=_RECIPE_SENSING)


@pytest.fixture
def tiny_checkpoint(tmp_path):
    """A factory: ``tiny_checkpoint(name="tiny.pt", fmt=None, env_config=None) -> Path`` saves
    an untrained recipe-format checkpoint (actors of 16 cells, one layer, built on paper-3 in
    ``env_config``'s physics) under ``tmp_path``; ``fmt`` replaces its format tag,
    ``env_config`` (an ``EnvConfig``) is stored as the physics it was trained in."""

    def save(name: str = "tiny.pt", fmt: str | None = None, env_config=None) -> Path:
        net = NetworkConfig(num_cells=16, depth=1)
        policy = make_policy(FormationEnv("paper-3", num_envs=1, config=env_config), net)
        actors = {g: actor.state_dict() for g, actor in zip(GROUPS, policy, strict=True)}
        ckpt = {"format": fmt or CHECKPOINT_FORMAT, "actors": actors, "network": asdict(net)}
        if env_config is not None:
            ckpt["env_config"] = env_config.to_dict()
        return save_atomic(ckpt, tmp_path / name)

    return save


ROOT = Path(__file__).resolve().parents[1]


@pytest.fixture
def one_thread():
    """Small tensors: one torch thread is faster than several, and does not contend."""
    threads = torch.get_num_threads()
    torch.set_num_threads(1)
    yield
    torch.set_num_threads(threads)


SHORT_RUN = [
    "collector.total_frames=1280",
    "collector.init_random_frames=640",
    "eval.interval_frames=0",
    "eval.formations=[]",
    "eval.compare_classical=false",
    "eval.render=false",
    "shield.report_rows=false",
    "checkpoint.interval_frames=0",
    "logger.backend=none",
    "logger.progress_bar=false",
    "train.time_budget_s=0",
    "threads=1",
]
"""Overrides of a short run of the recipe: its defaults (env, networks, losses, observation
options) with a tiny frame count and no evaluation."""


@pytest.fixture(scope="session")
def recipe_checkpoint(tmp_path_factory) -> Path:
    """The checkpoint of a short run of ``python recipes/ddpg_formation.py`` with its defaults
    (:data:`SHORT_RUN`), so that reuse examples run against what the recipe writes today."""
    run = tmp_path_factory.mktemp("recipe_run")
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "recipes" / "ddpg_formation.py"),
            *SHORT_RUN,
            f"output_dir={run}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
        env={**os.environ, "WANDB_MODE": "disabled", "MPLBACKEND": "Agg"},
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    return run / "checkpoint.pt"
