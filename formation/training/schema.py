"""The typed schema behind ``recipes/ddpg_formation.yaml``, and the checks its types cannot make.

Hydra merges the YAML onto these dataclasses in struct mode, so a mistyped key or a value of the
wrong type fails at start with a message that names it; :func:`check_config` then checks the
values (ranges, choices, formations, the env config) before anything is built. The YAML holds
every default (each with a one-line comment); these classes hold only the names and types
(``MISSING`` values).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from typing import Any

from omegaconf import MISSING, DictConfig, OmegaConf

from formation.config import EnvConfig
from formation.control.shield import check_shield_options
from formation.evaluation.suites import SUITES
from formation.models import GROUPS
from formation.training.collectors import CollectorOptions, RayOptions
from formation.tree import as_formation

__all__ = [
    "RecipeConfig",
    "register_schema",
    "check_config",
    "env_config",
    "shield_config",
    "collector_options",
]


@dataclass
class EnvConfigSection:
    """``env.config``: :class:`formation.EnvConfig`'s groups, each a mapping of its keys."""

    world: dict[str, Any] = MISSING
    obstacles: dict[str, Any] = MISSING
    vehicles: dict[str, Any] = MISSING
    sensing: dict[str, Any] = MISSING
    rewards: dict[str, Any] = MISSING
    randomization: dict[str, Any] = MISSING


@dataclass
class EnvSection:
    formation: str = MISSING
    num_envs: int = MISSING
    config: EnvConfigSection = field(default_factory=EnvConfigSection)


@dataclass
class RaySection:
    address: str | None = MISSING
    num_cpus: float = MISSING
    num_gpus: float = MISSING
    memory_mb: int = MISSING


@dataclass
class CollectorSection:
    frames_per_batch: int = MISSING
    total_frames: int = MISSING
    init_random_frames: int = MISSING
    workers: int = MISSING
    sync: bool = MISSING
    backend: str = MISSING
    ray: RaySection = field(default_factory=RaySection)


@dataclass
class BufferSection:
    memory_size: int = MISSING
    batch_size: int = MISSING


@dataclass
class OptimSection:
    actor_lr: float = MISSING
    critic_lr: float = MISSING
    updates_per_batch: int = MISSING
    max_grad_norm: float = MISSING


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


@dataclass
class ExplorationSection:
    sigma_init: float = MISSING
    sigma_end: float = MISSING
    annealing_fraction: float = MISSING


@dataclass
class TrainSection:
    time_budget_s: float = MISSING


@dataclass
class EvalSection:
    interval_frames: int = MISSING
    num_layouts_during_training: int = MISSING
    selection_error_weight: float = MISSING
    selection_formations: list[str] = MISSING
    average_fraction: float = MISSING
    snapshot_interval_frames: int = MISSING
    formations: list[str] = MISSING
    num_layouts: int = MISSING
    compare_classical: bool = MISSING
    render: bool = MISSING
    suites: list[str] = MISSING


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


def env_config(cfg: DictConfig) -> EnvConfig:
    """The training physics: :class:`~formation.EnvConfig` with the recipe's ``env.config``
    (``TypeError`` / ``ValueError`` name a mistyped key or a bad value)."""
    return EnvConfig.from_dict(OmegaConf.to_container(cfg.env.config, resolve=True))


def collector_options(cfg: DictConfig) -> CollectorOptions:
    """The ``collector`` section's choice of collector
    (:class:`~formation.training.collectors.CollectorOptions`)."""
    c = cfg.collector
    return CollectorOptions(
        workers=c.workers,
        sync=c.sync,
        backend=c.backend,
        ray=RayOptions(**OmegaConf.to_container(c.ray, resolve=True)),
    )


def shield_config(cfg: DictConfig) -> dict | None:
    """The checked :class:`~formation.control.shield.SafetyShield` options of the ``shield``
    section (``ValueError`` names a bad one), or ``None`` when ``shield.report_rows`` is
    false."""
    options = {k: v for k, v in cfg.shield.items() if k != "report_rows"}
    try:
        checked = check_shield_options(**options)
    except ValueError as err:
        raise ValueError(f"shield: {err}") from None
    return checked if cfg.shield.report_rows else None


def check_config(cfg: DictConfig) -> None:
    """Checks the values the schema's types cannot, before anything is built.

    Raises:
        ValueError: naming the first bad key (``TypeError`` for a mistyped ``env.config`` key).
    """
    choices = {
        "network.activation": (cfg.network.activation, ("tanh", "relu", "elu")),
        "logger.backend": (cfg.logger.backend, ("csv", "wandb", "none")),
        "logger.wandb_mode": (cfg.logger.wandb_mode, ("offline", "online", "disabled")),
        "collector.backend": (cfg.collector.backend, ("local", "ray")),
    }
    for key, (value, allowed) in choices.items():
        if value not in allowed:
            raise ValueError(f"{key} must be one of {allowed}, got {value!r}")
    positive = {
        "env.num_envs": cfg.env.num_envs,
        "collector.frames_per_batch": cfg.collector.frames_per_batch,
        "collector.total_frames": cfg.collector.total_frames,
        "buffer.memory_size": cfg.buffer.memory_size,
        "buffer.batch_size": cfg.buffer.batch_size,
        "optim.updates_per_batch": cfg.optim.updates_per_batch,
        "eval.snapshot_interval_frames": cfg.eval.snapshot_interval_frames,
        "collector.workers": cfg.collector.workers,
    }
    for key, value in positive.items():
        if value <= 0:
            raise ValueError(f"{key} must be > 0, got {value}")
    _check_collector(cfg)
    shield_config(cfg)
    if cfg.train.time_budget_s < 0:
        raise ValueError(
            f"train.time_budget_s must be >= 0 (0: no limit), got {cfg.train.time_budget_s}"
        )
    if not 0.0 <= cfg.eval.average_fraction <= 1.0:
        raise ValueError(
            f"eval.average_fraction must lie in [0, 1], got {cfg.eval.average_fraction}"
        )
    if not 0.0 < cfg.loss.gamma <= 1.0 or not 0.0 < cfg.loss.tau <= 1.0:
        raise ValueError("loss.gamma and loss.tau must lie in (0, 1]")
    if cfg.loss.teacher_weight < 0:
        raise ValueError(f"loss.teacher_weight must be >= 0, got {cfg.loss.teacher_weight}")
    for g in GROUPS:
        if cfg.loss.preactivation_weight[g] < 0:
            raise ValueError(
                f"loss.preactivation_weight.{g} must be >= 0, "
                f"got {cfg.loss.preactivation_weight[g]}"
            )
    env_config(cfg)
    _check_suites(cfg)
    training = as_formation(cfg.env.formation)
    evaluated = [as_formation(name) for name in cfg.eval.formations]
    for name in cfg.eval.selection_formations:
        chosen = as_formation(name)
        if chosen in evaluated or chosen == training:
            raise ValueError(
                f"eval.selection_formations: {name!r} is the training formation or one of "
                "eval.formations; model selection must use other formations"
            )


def _check_suites(cfg: DictConfig) -> None:
    for name in cfg.eval.suites:
        if name not in SUITES:
            raise ValueError(f"eval.suites: unknown suite {name!r}; suites: {', '.join(SUITES)}")
    if cfg.eval.suites and cfg.train.time_budget_s > 0:
        raise ValueError(
            "eval.suites with train.time_budget_s: the budget keeps time for the bank's rows "
            "only, so the suites would run past it; set one of them"
        )


def _check_collector(cfg: DictConfig) -> None:
    """Each worker steps ``env.num_envs / workers`` formations; a sync iteration takes
    ``frames_per_batch / workers`` frames of each."""
    c, workers = cfg.collector, cfg.collector.workers
    if cfg.env.num_envs % workers:
        raise ValueError(
            f"env.num_envs ({cfg.env.num_envs}) must be a multiple of collector.workers "
            f"({workers}): each worker steps env.num_envs / collector.workers formations"
        )
    if c.sync and c.frames_per_batch % workers:
        raise ValueError(
            f"collector.frames_per_batch ({c.frames_per_batch}) must be a multiple of "
            f"collector.workers ({workers}) with collector.sync=true"
        )
    if c.ray.num_cpus < 0 or c.ray.num_gpus < 0 or c.ray.memory_mb < 0:
        raise ValueError("collector.ray.num_cpus, num_gpus and memory_mb must be >= 0")
