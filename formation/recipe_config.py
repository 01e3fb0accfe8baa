"""The typed schema behind ``recipes/ddpg_formation.yaml``.

Hydra merges the YAML onto these dataclasses in struct mode, so a mistyped key or a value of the
wrong type fails at start with a message that names it. The YAML holds every default (each with a
one-line comment); these classes hold only the names and types (``MISSING`` values).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING

__all__ = ["RecipeConfig", "register_schema"]


@dataclass
class EnvSection:
    formation: str = MISSING
    mix_formations: list[str] = MISSING
    mix_share: float = MISSING
    num_envs: int = MISSING
    overrides: dict[str, Any] = MISSING


@dataclass
class CollectorSection:
    frames_per_batch: int = MISSING
    total_frames: int = MISSING
    init_random_frames: int = MISSING


@dataclass
class BufferSection:
    memory_size: int = MISSING
    batch_size: int = MISSING


@dataclass
class OptimSection:
    actor_lr: float = MISSING
    critic_lr: float = MISSING
    updates_per_batch: int = MISSING
    leader_updates_per_batch: int | None = MISSING
    actor_update_interval: int = MISSING
    max_grad_norm: float = MISSING
    weight_decay: float = MISSING
    fused: bool = MISSING


@dataclass
class GroupWeights:
    leader: float = MISSING
    followers: float = MISSING


@dataclass
class LossSection:
    gamma: float = MISSING
    tau: float = MISSING
    preactivation_weight: GroupWeights = field(default_factory=GroupWeights)
    teacher_weight: float = MISSING


@dataclass
class NetworkSection:
    num_cells: int = MISSING
    depth: int = MISSING
    activation: str = MISSING
    critic_layer_norm: bool = MISSING


@dataclass
class ExplorationSection:
    sigma_init: float = MISSING
    sigma_end: float = MISSING
    annealing_fraction: float = MISSING
    teacher_share_init: float = MISSING
    teacher_share_fraction: float = MISSING


@dataclass
class TrainSection:
    time_budget_s: float = MISSING
    budget_includes_report: bool = MISSING


@dataclass
class EvalSection:
    interval_frames: int = MISSING
    num_layouts_during_training: int = MISSING
    use_best: bool = MISSING
    selection_error_weight: float = MISSING
    selection_formations: list[str] = MISSING
    keep_validated: bool = MISSING
    average_fraction: float = MISSING
    snapshot_interval_frames: int | None = MISSING
    formations: list[str] = MISSING
    num_layouts: int = MISSING
    compare_classical: bool = MISSING
    render: bool = MISSING


@dataclass
class ShieldSection:
    report_rows: bool = MISSING
    horizon_steps: int = MISSING
    leader_turn_angle: float = MISSING
    margin: float = MISSING
    turn_candidates: int = MISSING


@dataclass
class LoggerSection:
    backend: str = MISSING
    project: str = MISSING
    exp_name: str = MISSING
    wandb_mode: str = MISSING
    progress_bar: bool = MISSING


@dataclass
class CheckpointSection:
    interval_frames: int = MISSING
    resume: str | None = MISSING


@dataclass
class RecipeConfig:
    seed: int = MISSING
    device: str = MISSING
    threads: int = MISSING
    output_dir: str | None = MISSING
    env: EnvSection = field(default_factory=EnvSection)
    collector: CollectorSection = field(default_factory=CollectorSection)
    buffer: BufferSection = field(default_factory=BufferSection)
    optim: OptimSection = field(default_factory=OptimSection)
    loss: LossSection = field(default_factory=LossSection)
    network: NetworkSection = field(default_factory=NetworkSection)
    exploration: ExplorationSection = field(default_factory=ExplorationSection)
    train: TrainSection = field(default_factory=TrainSection)
    eval: EvalSection = field(default_factory=EvalSection)
    shield: ShieldSection = field(default_factory=ShieldSection)
    logger: LoggerSection = field(default_factory=LoggerSection)
    checkpoint: CheckpointSection = field(default_factory=CheckpointSection)


def register_schema(name: str = "recipe_schema") -> None:
    """Registers :class:`RecipeConfig` with Hydra's ConfigStore under ``name``."""
    from hydra.core.config_store import ConfigStore

    ConfigStore.instance().store(name=name, node=RecipeConfig)
