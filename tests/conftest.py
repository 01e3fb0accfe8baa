"""Fixtures shared by several test modules."""

from dataclasses import asdict
from pathlib import Path

import pytest
import torch


@pytest.fixture
def tiny_checkpoint(tmp_path):
    """A factory: ``tiny_checkpoint(name="tiny.pt", fmt=None, env_config=None) -> Path`` saves
    an untrained recipe-format checkpoint (actors of 16 cells, one layer, built on paper-3)
    under ``tmp_path``; ``fmt`` replaces its format tag, ``env_config`` (an ``EnvConfig``)
    stores the physics it was trained in."""
    from formation import FormationEnv
    from formation.models import CHECKPOINT_FORMAT, GROUPS, NetworkConfig, make_policy

    def save(name: str = "tiny.pt", fmt: str | None = None, env_config=None) -> Path:
        net = NetworkConfig(num_cells=16, depth=1)
        policy = make_policy(FormationEnv("paper-3", num_envs=1), net)
        actors = {g: actor.state_dict() for g, actor in zip(GROUPS, policy, strict=True)}
        ckpt = {"format": fmt or CHECKPOINT_FORMAT, "actors": actors, "network": asdict(net)}
        if env_config is not None:
            ckpt["env_config"] = env_config.to_dict()
        path = tmp_path / name
        torch.save(ckpt, path)
        return path

    return save
