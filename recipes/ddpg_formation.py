"""DDPG for distributed, scalable leader-follower formations, on TorchRL.

    python recipes/ddpg_formation.py                      # train on paper-3, evaluate 3/5/9/27
    python recipes/ddpg_formation.py collector.total_frames=64000 eval.render=false
    python recipes/ddpg_formation.py checkpoint.resume=outputs/<run>/checkpoint.pt
    python recipes/ddpg_formation.py collector.workers=2 collector.sync=false   # 2 env processes

Every vehicle acts on its own local observation; the leader group and the follower group each
have one actor and one critic (``MultiAgentMLP``, ``share_params=True``, ``centralized=False``),
so the follower policy learned on ``paper-3`` drives formations of any size. Per group: a
``DDPGLoss`` with a penalty on the actor's pre-tanh output (``formation.training.losses``), a
soft target update, an Adam pair and a replay buffer (``formation.training.learner``); the
followers' loss also pulls them towards the classical controller's actions
(``formation.training.teacher``). Every hyper-parameter is in ``ddpg_formation.yaml``; the run's
report is written under ``outputs/<run>/``.

``main`` reads top to bottom: set up, resume, the classical rows of the report (measured first,
for the time budget), train, checkpoint, report.
"""

from __future__ import annotations

import functools
import json
import math
import time
import warnings
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from torchrl.record.loggers import get_logger

from formation.models import NetworkConfig
from formation.training.budget import RunBudget
from formation.training.checkpointing import TrainState, resume, save_checkpoint
from formation.training.collectors import EnvFactory, PolicyFactory, make_collector
from formation.training.learner import annealing_steps, make_learners, make_training_env
from formation.training.loop import Schedule, train, validate
from formation.training.report import classical_rows, write_report
from formation.training.schema import (
    check_config,
    collector_options,
    env_config,
    register_schema,
    shield_config,
)

register_schema()


def setup(cfg: DictConfig) -> Path:
    """Checks the config, sets torch's threads and seed, and makes the run folder (with its
    ``config.yaml``)."""
    check_config(cfg)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    out = Path(cfg.output_dir or f"outputs/{stamp}_{cfg.logger.exp_name}")
    out.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, out / "config.yaml")
    return out


def iterations(cfg: DictConfig) -> int:
    """The run's collector iterations (the noise anneals over a share of them)."""
    return math.ceil(cfg.collector.total_frames / cfg.collector.frames_per_batch)


def build(cfg: DictConfig):
    """The training env, both groups' learners and the exploration policy."""
    env = make_training_env(
        cfg.env.formation,
        cfg.env.num_envs,
        cfg.seed,
        env_config(cfg),
        device=cfg.device,
        teacher=cfg.loss.teacher_weight > 0,
    )
    learners, explore = make_learners(
        env,
        NetworkConfig(**OmegaConf.to_container(cfg.network)),
        iterations=iterations(cfg),
        sigma_init=cfg.exploration.sigma_init,
        sigma_end=cfg.exploration.sigma_end,
        annealing_fraction=cfg.exploration.annealing_fraction,
        gamma=cfg.loss.gamma,
        tau=cfg.loss.tau,
        preactivation_weight=cfg.loss.preactivation_weight,
        teacher_weight=cfg.loss.teacher_weight,
        actor_lr=cfg.optim.actor_lr,
        critic_lr=cfg.optim.critic_lr,
        max_grad_norm=cfg.optim.max_grad_norm,
        updates_per_batch=cfg.optim.updates_per_batch,
        memory_size=cfg.buffer.memory_size,
        batch_size=cfg.buffer.batch_size,
        device=cfg.device,
    )
    return env, learners, explore


def measure_classical_rows(cfg: DictConfig, env, budget: RunBudget, remaining: int) -> list:
    """The report's classical rows, computed before training: they depend on no training, and
    their time is what the budget keeps for the rest of the report (the DDPG rows, renders)."""
    if not cfg.eval.compare_classical:
        if cfg.train.time_budget_s and remaining > 0:
            warnings.warn(
                "train.time_budget_s with eval.compare_classical=false: the budget keeps no "
                "reserve for the report (the classical rows' time is its measured cost)",
                stacklevel=1,
            )
        return []
    t0 = time.perf_counter()
    rows = classical_rows(
        cfg.eval.formations,
        cfg.eval.num_layouts,
        env.config.to_dict(),
        shield=shield_config(cfg),
        device=cfg.device,
    )
    budget.reserve(time.perf_counter() - t0)
    return rows


def make_logger(cfg: DictConfig, out: Path):
    """The ``logger.backend`` logger writing under ``out/logs`` (None for ``none``)."""
    if cfg.logger.backend == "none":
        return None
    kwargs = {}
    if cfg.logger.backend == "wandb":
        kwargs["wandb_kwargs"] = {
            "project": cfg.logger.project,
            "mode": cfg.logger.wandb_mode,
            "dir": str(out),
            "config": OmegaConf.to_container(cfg, resolve=True),
        }
    return get_logger(cfg.logger.backend, str(out / "logs"), cfg.logger.exp_name, **kwargs)


def collection(cfg: DictConfig, env, explore):
    """The collector of ``collector.workers`` / ``sync`` / ``backend``, bound to all but the
    frames left (``formation.training.collectors``): the workers build their env and policy
    from these factories."""
    workers = cfg.collector.workers
    return functools.partial(
        make_collector,
        collector_options(cfg),
        env,
        explore,
        env_factory=EnvFactory(
            cfg.env.formation,
            cfg.env.num_envs // workers,
            env.base_env.config,
            seed=cfg.seed,
            device=cfg.device,
            teacher=cfg.loss.teacher_weight > 0,
        ),
        policy_factory=PolicyFactory(
            cfg.env.formation,
            env.base_env.config,
            NetworkConfig(**OmegaConf.to_container(cfg.network)),
            sigma_init=cfg.exploration.sigma_init,
            sigma_end=cfg.exploration.sigma_end,
            annealing_num_steps=annealing_steps(
                iterations(cfg), cfg.exploration.annealing_fraction
            ),
            device=cfg.device,
        ),
        frames_per_batch=cfg.collector.frames_per_batch,
        seed=cfg.seed,
        device=cfg.device,
        num_threads=cfg.threads if cfg.threads > 0 else None,
    )


def train_loop(cfg: DictConfig, out: Path, env, explore, learners, state, budget, save) -> dict:
    """Trains from ``state`` to ``collector.total_frames`` (or the budget's end); returns the
    timing."""
    progress = None
    if cfg.logger.progress_bar:
        from tqdm import tqdm  # only for a live bar

        progress = tqdm(total=cfg.collector.total_frames, initial=state.frames, unit="frames")
    schedule = Schedule(
        total_frames=cfg.collector.total_frames,
        frames_per_batch=cfg.collector.frames_per_batch,
        init_random_frames=cfg.collector.init_random_frames,
        eval_interval_frames=cfg.eval.interval_frames,
        snapshot_interval_frames=cfg.eval.snapshot_interval_frames,
        average_fraction=cfg.eval.average_fraction,
        checkpoint_interval_frames=cfg.checkpoint.interval_frames,
    )
    validation = functools.partial(
        validate,
        network=OmegaConf.to_container(cfg.network),
        formations=[cfg.env.formation, *cfg.eval.selection_formations],
        config=env.base_env.config,
        num_layouts=cfg.eval.num_layouts_during_training,
        error_weight=cfg.eval.selection_error_weight,
        device=cfg.device,
    )
    timing = train(
        env,
        explore,
        learners,
        state,
        schedule,
        budget,
        validation=validation,
        save=lambda name, collector: save(out / name, collector),
        device=cfg.device,
        logger=make_logger(cfg, out),
        progress=progress,
        make_collector=collection(cfg, env, explore),
        parallel_groups=torch.get_num_threads() > 1,  # threads=1: one core, one thread
    )
    if progress is not None:
        progress.close()
    (out / "timing.json").write_text(json.dumps(timing, indent=2))
    return timing


def report(cfg: DictConfig, out: Path, ckpt: Path, state: TrainState, classical, timing, budget):
    """The report of ``ckpt`` (and the classical rows beside it) under ``out``."""
    t0 = time.perf_counter()
    path = write_report(
        out,
        ckpt,
        state.history,
        state.evals,
        formations=cfg.eval.formations,
        num_layouts=cfg.eval.num_layouts,
        render=cfg.eval.render,
        shield=shield_config(cfg),
        classical=classical,
        suites=list(cfg.eval.suites),
        device=cfg.device,
    )
    if timing is not None:
        timing["report_s"] = time.perf_counter() - t0  # the DDPG rows, the renders, the plots
        timing["run_s"] = budget.elapsed_s()
        (out / "timing.json").write_text(json.dumps(timing, indent=2))
        print(f"run: {timing['run_s']:.0f} s ({timing['train_time_s']:.0f} s of training)")
    print(f"report: {path}")


@hydra.main(version_base="1.3", config_path=".", config_name="ddpg_formation")
def main(cfg: DictConfig) -> None:
    started = time.perf_counter()  # the run's clock starts with the recipe, its setup included
    out = setup(cfg)
    env, learners, explore = build(cfg)
    state = TrainState()
    if cfg.checkpoint.resume:
        state = resume(cfg.checkpoint.resume, learners, env.base_env, cfg.eval.average_fraction)

    def save(path: Path, collector=None) -> Path:
        return save_checkpoint(
            path,
            state,
            learners,
            env.base_env,
            recipe_config=OmegaConf.to_container(cfg, resolve=True),
            network=OmegaConf.to_container(cfg.network),
            collector=collector,
        )

    budget = RunBudget(cfg.train.time_budget_s, spent_s=state.train_time_s, started=started)
    remaining = cfg.collector.total_frames - state.frames
    classical = measure_classical_rows(cfg, env.base_env, budget, remaining)
    timing = None
    if remaining > 0:
        timing = train_loop(cfg, out, env, explore, learners, state, budget, save)
    ckpt = save(out / "checkpoint.pt")
    report(cfg, out, ckpt, state, classical, timing, budget)


if __name__ == "__main__":
    main()
