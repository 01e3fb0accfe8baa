"""Fixtures shared by several test modules."""

from dataclasses import asdict
from pathlib import Path

import pytest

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
