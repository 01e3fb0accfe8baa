"""DDPG for distributed, scalable leader-follower formations, on TorchRL.

    python recipes/ddpg_formation.py                      # train on paper-3, evaluate 3/5/9/27
    python recipes/ddpg_formation.py collector.total_frames=64000 eval.render=false
    python recipes/ddpg_formation.py checkpoint.resume=outputs/<run>/checkpoint.pt

Every vehicle acts on its own local observation; the leader group and the follower group each
have one actor and one critic (``MultiAgentMLP``, ``share_params=True``, ``centralized=False``),
so the follower policy learned on ``paper-3`` drives formations of any size. One ``DDPGLoss``
(with a penalty on the actor's pre-tanh output, ``formation.losses``),
``SoftUpdate`` (as one fused lerp, ``formation.losses.ForeachSoftUpdate``), Adam pair and replay
buffer per group. Every hyper-parameter is in
``ddpg_formation.yaml``; the run's report is written under ``outputs/<run>/``.
"""

from __future__ import annotations

import json
import math
import time
import warnings
from pathlib import Path

import hydra
import torch
from omegaconf import DictConfig, OmegaConf
from tensordict.nn import TensorDictSequential
from torchrl.collectors import Collector
from torchrl.data import LazyTensorStorage, RandomSampler, TensorDictReplayBuffer
from torchrl.envs import RewardSum, TransformedEnv
from torchrl.modules import AdditiveGaussianModule
from torchrl.objectives import ValueEstimators
from torchrl.record.loggers import get_logger

from formation import EnvConfig, Event, FormationEnv
from formation.budget import RunBudget
from formation.checkpoint import save_atomic
from formation.losses import ForeachSoftUpdate, PreactivationPenaltyDDPGLoss, group_keys
from formation.models import (
    CHECKPOINT_FORMAT,
    GROUPS,
    NetworkConfig,
    average_weights,
    averaging_window_start,
    load_checkpoint,
    make_actor,
    make_critic,
)
from formation.recipe_config import register_schema
from formation.teacher import TEACHER_KEY, ClassicalFollowerLabels, TeacherActionMix
from formation.tree import as_formation

register_schema()


# ----------------------------------------------------------------------------- setup helpers
def check_config(cfg: DictConfig) -> None:
    """Checks the values the schema's types cannot, before anything is built."""
    choices = {
        "network.activation": (cfg.network.activation, ("tanh", "relu", "elu")),
        "logger.backend": (cfg.logger.backend, ("csv", "wandb", "none")),
        "logger.wandb_mode": (cfg.logger.wandb_mode, ("offline", "online", "disabled")),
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
    }
    if (cfg.eval.snapshot_interval_frames or 0) < 0:
        raise ValueError(
            "eval.snapshot_interval_frames must be >= 0 or null, "
            f"got {cfg.eval.snapshot_interval_frames}"
        )
    positive["optim.actor_update_interval"] = cfg.optim.actor_update_interval
    if cfg.optim.leader_updates_per_batch is not None:
        positive["optim.leader_updates_per_batch"] = cfg.optim.leader_updates_per_batch
    for key, value in positive.items():
        if value <= 0:
            raise ValueError(f"{key} must be > 0, got {value}")
    from formation.report import shield_options

    try:
        shield_options(cfg)
    except ValueError as err:
        raise ValueError(f"shield: {err}") from None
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
    EnvConfig().replace(**OmegaConf.to_container(cfg.env.overrides))  # names a mistyped key
    training = as_formation(cfg.env.formation)
    evaluated = [as_formation(name) for name in cfg.eval.formations]
    for name in cfg.eval.selection_formations:
        chosen = as_formation(name)
        if chosen in evaluated or chosen == training:
            raise ValueError(
                f"eval.selection_formations: {name!r} is the training formation or one of "
                "eval.formations; model selection must use other formations"
            )
    for name in cfg.env.mix_formations:
        if as_formation(name) in evaluated:
            raise ValueError(
                f"env.mix_formations: {name!r} is one of eval.formations; the evaluated "
                "formations stay out of training"
            )
    if not 0.0 <= cfg.exploration.teacher_share_init <= 1.0:
        raise ValueError(
            "exploration.teacher_share_init must lie in [0, 1], "
            f"got {cfg.exploration.teacher_share_init}"
        )
    if not 0.0 < cfg.exploration.teacher_share_fraction <= 1.0:
        raise ValueError(
            "exploration.teacher_share_fraction must lie in (0, 1], "
            f"got {cfg.exploration.teacher_share_fraction}"
        )
    if cfg.exploration.teacher_share_init > 0 and cfg.loss.teacher_weight <= 0:
        raise ValueError(
            "exploration.teacher_share_init > 0 needs loss.teacher_weight > 0: the teacher's "
            "actions are the labels that the teacher term computes"
        )


def run_dir(cfg: DictConfig) -> Path:
    if cfg.output_dir:
        return Path(cfg.output_dir)
    stamp = time.strftime("%Y-%m-%d_%H-%M-%S")
    return Path("outputs") / f"{stamp}_{cfg.logger.exp_name}"


def make_env(cfg: DictConfig, num_envs: int, seed: int) -> TransformedEnv:
    env = FormationEnv(
        formation=cfg.env.formation,
        num_envs=num_envs,
        seed=seed,
        device=cfg.device,
        mix=list(cfg.env.mix_formations),
        mix_share=cfg.env.mix_share,
        **OmegaConf.to_container(cfg.env.overrides),
    )
    # (g, "episode_reward"): the running return of each vehicle, for the learning curves.
    transformed = TransformedEnv(
        env,
        RewardSum(in_keys=[(g, "reward") for g in GROUPS], reset_keys=["_reset"] * len(GROUPS)),
    )
    if cfg.loss.teacher_weight > 0:  # ("followers", "teacher_action") beside every observation
        transformed.append_transform(ClassicalFollowerLabels(env))
    return transformed


def make_logger(cfg: DictConfig, out: Path):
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


def group_batch(batch, group: str, teacher: bool = False):
    """The transitions one group's loss needs, flattened over envs, time and nothing else
    (``teacher``: with the followers' ``TEACHER_KEY`` too)."""
    keys = [(group, "observation"), (group, "action")] + [
        ("next", group, k) for k in ("observation", "reward", "done", "terminated")
    ]
    if teacher:
        keys.append(TEACHER_KEY)
    return batch.select(*keys).reshape(-1)


def updates_per_batch(cfg: DictConfig, group: str) -> int:
    """Gradient steps of ``group`` per iteration: ``optim.updates_per_batch``, or the leader's
    ``optim.leader_updates_per_batch`` where set."""
    if group == "leader" and cfg.optim.leader_updates_per_batch is not None:
        return cfg.optim.leader_updates_per_batch
    return cfg.optim.updates_per_batch


def make_loss(cfg: DictConfig, group: str, actor, critic) -> PreactivationPenaltyDDPGLoss:
    """One group's DDPG loss (SPEC §8: TD(0), target actor and critic), its keys under
    ``group``; the followers' includes the teacher term when ``loss.teacher_weight > 0``."""
    taught = group == "followers" and cfg.loss.teacher_weight > 0
    loss = PreactivationPenaltyDDPGLoss(
        actor,
        critic,
        preactivation_key=actor[0].out_keys[0],  # the MLP's output, before the tanh
        preactivation_weight=cfg.loss.preactivation_weight[group],
        teacher_key=TEACHER_KEY if taught else None,
        teacher_weight=cfg.loss.teacher_weight if taught else 0.0,
        delay_actor=True,
        delay_value=True,
    )
    loss.set_keys(**group_keys(group))
    loss.make_value_estimator(ValueEstimators.TD0, gamma=cfg.loss.gamma)
    return loss


def make_optimizers(cfg: DictConfig, loss) -> dict:
    """``{loss term: Adam}``: the actor's and the critic's, each over its own parameters."""
    kwargs = {"weight_decay": cfg.optim.weight_decay, "fused": cfg.optim.fused or None}
    return {
        "loss_actor": torch.optim.Adam(
            loss.actor_network_params.flatten_keys().values(), lr=cfg.optim.actor_lr, **kwargs
        ),
        "loss_value": torch.optim.Adam(
            loss.value_network_params.flatten_keys().values(), lr=cfg.optim.critic_lr, **kwargs
        ),
    }


def gradient_step(cfg: DictConfig, loss, optims: dict, sample, actor: bool = True):
    """One gradient step of each of ``optims`` on its term of ``loss(sample)`` (clipped at
    ``optim.max_grad_norm``); returns the loss's output. ``actor=False``: the critic's step
    alone, on ``loss.loss_value(sample)`` (``optim.actor_update_interval``). The soft target
    update is the caller's."""
    if actor:
        values = loss(sample)
    else:
        value, metadata = loss.loss_value(sample)
        values = {"loss_value": value, **metadata}
        optims = {"loss_value": optims["loss_value"]}
    for name, opt in optims.items():
        values[name].backward()
        if cfg.optim.max_grad_norm > 0:
            torch.nn.utils.clip_grad_norm_(
                opt.param_groups[0]["params"],
                cfg.optim.max_grad_norm,
                foreach=cfg.optim.fused or None,
            )
        opt.step()
        opt.zero_grad()
    return values


def validate(actors: dict, env_config: EnvConfig, cfg: DictConfig) -> dict:
    """Deterministic policy with the actor weights ``actors`` (``{group: state_dict}``) over the
    validation layouts (never the evaluation bank), on the training formation and on
    ``eval.selection_formations``: the success curve (training formation) and the choice of
    ``best.pt`` (the score, averaged over all of them) come from here."""
    from formation.evaluate import evaluate

    # the same weights, rebuilt for each formation's size
    weights = {"actors": actors, "network": OmegaConf.to_container(cfg.network)}
    scores, results = [], {}
    # Rebuilding networks draws initial weights: fork the RNG, so that the training's random
    # stream is the same with or without selection formations.
    with torch.random.fork_rng(devices=[]):
        for name in [cfg.env.formation, *cfg.eval.selection_formations]:
            result = evaluate(
                weights,
                name,
                config=env_config,
                num_layouts=cfg.eval.num_layouts_during_training,
                layouts="validation",
                device=cfg.device,
            )
            settled = result["formation_error"]["overall"]["settled_rel"]
            settled = 1.0 if settled is None else min(1.0, settled)
            results[name] = (result["success_rate"], settled)
            # success, less a weight times the settled slot error (a share of d)
            scores.append(result["success_rate"] - cfg.eval.selection_error_weight * settled)
    success, settled = results[cfg.env.formation]
    return {
        "success": success,
        "settled_error": settled,
        "selection_success": {name: s for name, (s, _) in results.items()},
        "selection_settled_error": {name: e for name, (_, e) in results.items()},
        "score": sum(scores) / len(scores),
    }


# ----------------------------------------------------------------------------- the recipe
@hydra.main(version_base="1.3", config_path=".", config_name="ddpg_formation")
def main(cfg: DictConfig) -> None:  # noqa: C901 - a recipe reads top to bottom
    started = time.perf_counter()
    check_config(cfg)
    if cfg.threads > 0:
        torch.set_num_threads(cfg.threads)
    torch.manual_seed(cfg.seed)
    out = run_dir(cfg)
    out.mkdir(parents=True, exist_ok=True)
    OmegaConf.save(cfg, out / "config.yaml")

    # Environment: num_envs formations of the training formation, stepped as one batch.
    env = make_env(cfg, cfg.env.num_envs, cfg.seed)
    base_env = env.base_env
    net = NetworkConfig(**OmegaConf.to_container(cfg.network))

    # Per group: a deterministic actor, its exploration noise, a critic, a DDPG loss.
    iterations = math.ceil(cfg.collector.total_frames / cfg.collector.frames_per_batch)
    actors = {g: make_actor(base_env, g, net) for g in GROUPS}
    critics = {g: make_critic(base_env, g, net) for g in GROUPS}
    noise = {
        g: AdditiveGaussianModule(
            spec=base_env.full_action_spec_unbatched[g, "action"],
            sigma_init=cfg.exploration.sigma_init,
            sigma_end=cfg.exploration.sigma_end,
            annealing_num_steps=max(1, int(cfg.exploration.annealing_fraction * iterations)),
            action_key=(g, "action"),
            device=cfg.device,
        )
        for g in GROUPS
    }
    # exploration.teacher_share_init > 0: a share of the followers' steps execute the teacher's
    # action (before the noise), falling to 0
    mix = (
        TeacherActionMix(
            cfg.exploration.teacher_share_init,
            max(1, int(cfg.exploration.teacher_share_fraction * iterations)),
        )
        if cfg.exploration.teacher_share_init > 0
        else None
    )
    explore = TensorDictSequential(
        *(
            TensorDictSequential(
                actors[g], *([mix] if mix is not None and g == "followers" else []), noise[g]
            )
            for g in GROUPS
        )
    )
    with torch.no_grad():  # materialise every network once on a real TensorDict
        explore(env.reset())

    losses, updaters, optims = {}, {}, {}
    teacher = cfg.loss.teacher_weight > 0
    for g in GROUPS:
        losses[g] = make_loss(cfg, g, actors[g], critics[g])
        updaters[g] = ForeachSoftUpdate(losses[g], tau=cfg.loss.tau)
        optims[g] = make_optimizers(cfg, losses[g])
    buffers = {
        g: TensorDictReplayBuffer(
            storage=LazyTensorStorage(cfg.buffer.memory_size, device=cfg.device),
            sampler=RandomSampler(),
            batch_size=cfg.buffer.batch_size,
        )
        for g in GROUPS
    }

    # Resume: networks, targets, optimisers, noise, counters and RNG states.
    frames, iteration, history, evals, train_time = 0, 0, [], [], 0.0
    steps = {g: 0 for g in GROUPS}  # gradient steps per group (optim.actor_update_interval)
    # eval.average_fraction > 0: {"frames", "actors"} of the snapshots in the last share of
    # collector.total_frames (the latest alone before that, averaging_window_start), and their
    # mean, the policy every checkpoint deploys (None: current weights)
    snapshots, averaged = [], None
    if cfg.checkpoint.resume:
        ckpt = load_checkpoint(cfg.checkpoint.resume)
        for g in GROUPS:
            losses[g].load_state_dict(ckpt["losses"][g])
            for name, opt in optims[g].items():
                opt.load_state_dict(ckpt["optimizers"][g][name])
                for group in opt.param_groups:  # this config's kernel, not the checkpoint's
                    group["fused"] = cfg.optim.fused or None
            noise[g].sigma.copy_(ckpt["sigma"][g])
        if mix is not None:
            if ckpt.get("teacher_share") is None:
                raise ValueError(
                    f"{cfg.checkpoint.resume} was trained without exploration.teacher_share_init;"
                    " resume it with exploration.teacher_share_init=0"
                )
            mix.share.copy_(ckpt["teacher_share"])
        frames, iteration = ckpt["counters"]["frames"], ckpt["counters"]["iteration"]
        steps = dict(ckpt["counters"].get("steps", steps))
        train_time = ckpt["counters"]["train_time_s"]
        history, evals = ckpt["history"], ckpt["evals"]
        if cfg.eval.average_fraction > 0 and ckpt.get("snapshots"):
            snapshots = ckpt["snapshots"]
            averaged = average_weights([s["actors"] for s in snapshots])
        torch.set_rng_state(ckpt["rng"]["torch"])
        base_env._gen.set_state(ckpt["rng"]["env"])

    def deployed() -> dict:
        """The actor weights that checkpoints deploy and validations measure."""
        return averaged or {g: actors[g].state_dict() for g in GROUPS}

    def checkpoint(path: Path) -> Path:
        return save_atomic(
            {
                "format": CHECKPOINT_FORMAT,
                "config": OmegaConf.to_container(cfg, resolve=True),
                "formation": base_env.formation.to_dict(),
                "env_config": base_env.config.to_dict(),
                "network": OmegaConf.to_container(cfg.network),
                "actors": deployed(),
                "snapshots": snapshots,
                "losses": {g: losses[g].state_dict() for g in GROUPS},
                "optimizers": {
                    g: {k: o.state_dict() for k, o in optims[g].items()} for g in GROUPS
                },
                "sigma": {g: noise[g].sigma.detach().clone() for g in GROUPS},
                "teacher_share": None if mix is None else mix.share.detach().clone(),
                "counters": {
                    "frames": frames,
                    "iteration": iteration,
                    "train_time_s": train_time,
                    "steps": steps,
                },
                "history": history,
                "evals": evals,
                "rng": {"torch": torch.get_rng_state(), "env": base_env._gen.get_state()},
            },
            path,
        )

    remaining = cfg.collector.total_frames - frames
    # The classical controller's rows of the report depend on no training: computed first, their
    # time is what the budget keeps for the rest of the report (the DDPG rows and the renders).
    from formation.report import classical_rows, write_report

    budget = RunBudget(
        cfg.train.time_budget_s,
        spent_s=train_time,
        include_report=cfg.train.budget_includes_report,
        started=started,  # the run's clock starts with the recipe, its setup included
    )
    classical = []
    if cfg.eval.compare_classical:
        t0 = time.perf_counter()
        classical = classical_rows(cfg, base_env.config.to_dict())
        budget.reserve(time.perf_counter() - t0)
    elif cfg.train.time_budget_s and cfg.train.budget_includes_report and remaining > 0:
        warnings.warn(
            "train.budget_includes_report needs eval.compare_classical=true (the classical "
            "rows' time is the report's measured cost): train.time_budget_s bounds this run "
            "without a reserve for the report",
            stacklevel=1,
        )
    logger = make_logger(cfg, out)
    progress = None
    if cfg.logger.progress_bar and remaining > 0:
        from tqdm import tqdm

        progress = tqdm(total=cfg.collector.total_frames, initial=frames, unit="frames")

    next_eval = (
        (frames // cfg.eval.interval_frames + 1) * cfg.eval.interval_frames
        if cfg.eval.interval_frames
        else None
    )
    # eval.average_fraction > 0: a snapshot of the actors for the average every this many frames
    snapshot_every = (
        cfg.eval.interval_frames
        if cfg.eval.snapshot_interval_frames is None
        else cfg.eval.snapshot_interval_frames
    )
    next_snapshot = (
        (frames // snapshot_every + 1) * snapshot_every
        if snapshot_every and cfg.eval.average_fraction > 0
        else None
    )
    next_ckpt = (
        (frames // cfg.checkpoint.interval_frames + 1) * cfg.checkpoint.interval_frames
        if cfg.checkpoint.interval_frames
        else None
    )
    if remaining > 0:
        collector = Collector(
            env,
            explore,
            frames_per_batch=cfg.collector.frames_per_batch,
            total_frames=remaining,
            init_random_frames=max(0, cfg.collector.init_random_frames - frames),
            device=cfg.device,
            auto_register_policy_transforms=False,
        )
        start = time.perf_counter() - train_time
        t_updates, n_updates = 0.0, 0  # this process's gradient steps (a resume's excluded)
        t_validation = 0.0  # the last validation's seconds
        mark = time.perf_counter()  # an iteration's usual work (collection, updates) since here
        for batch in collector:
            iteration += 1
            frames += batch.numel()
            row = {"frames": frames, "iteration": iteration}

            # Learning curves: per-step reward terms and finished episodes' returns.
            nxt = batch["next"]
            done = nxt["done"].squeeze(-1)
            for g in GROUPS:
                for term, value in nxt[g, "reward_terms"].items():
                    row[f"train/{g}/{term}"] = float(value.mean())
                if done.any():
                    row[f"train/{g}/return"] = float(nxt[g, "episode_reward"][done].mean())
            if done.any():
                row["train/success"] = float(
                    (nxt["event"].squeeze(-1)[done] == Event.GOAL).float().mean()
                )
                row["train/episodes"] = int(done.sum())

            t0 = time.perf_counter()
            for g in GROUPS:
                buffers[g].extend(group_batch(batch, g, teacher and g == "followers"))
                if frames < cfg.collector.init_random_frames:
                    continue
                for _ in range(updates_per_batch(cfg, g)):
                    steps[g] += 1  # this group's gradient steps, the actor's every interval-th
                    actor_step = steps[g] % cfg.optim.actor_update_interval == 0
                    values = gradient_step(
                        cfg, losses[g], optims[g], buffers[g].sample(), actor=actor_step
                    )
                    updaters[g].step()
                    n_updates += 1
                    if actor_step:
                        row[f"loss/{g}/actor"] = float(values["loss_actor"].detach())
                        row[f"loss/{g}/preactivation"] = float(values["loss_preactivation"])
                        if "loss_teacher" in values:
                            row[f"loss/{g}/teacher"] = float(values["loss_teacher"])
                row[f"loss/{g}/value"] = float(values["loss_value"].detach())
                noise[g].step(1)
                row[f"train/{g}/sigma"] = float(noise[g].sigma)
                if mix is not None and g == "followers":
                    mix.step(1)
                    row["train/followers/teacher_share"] = float(mix.share)
            t_updates += time.perf_counter() - t0
            collector.update_policy_weights_()
            if frames >= cfg.collector.init_random_frames:  # an iteration with gradient steps
                budget.iteration(time.perf_counter() - mark)
            train_time = time.perf_counter() - start
            row["time_s"] = train_time

            if next_snapshot is not None and frames >= next_snapshot:
                next_snapshot += snapshot_every
                weights = {
                    g: {k: v.detach().clone() for k, v in actors[g].state_dict().items()}
                    for g in GROUPS
                }
                oldest = averaging_window_start(
                    frames, cfg.collector.total_frames, cfg.eval.average_fraction
                )
                snapshots = [
                    s
                    for s in [*snapshots, {"frames": frames, "actors": weights}]
                    if s["frames"] >= oldest
                ]
                averaged = average_weights([s["actors"] for s in snapshots])
            if next_eval is not None and frames >= next_eval:
                next_eval += cfg.eval.interval_frames
                t0 = time.perf_counter()
                result = validate(deployed(), base_env.config, cfg)
                t_validation = time.perf_counter() - t0
                evals.append({"frames": frames, "time_s": train_time, **result})
                row["eval/success"] = result["success"]
                row["eval/settled_error"] = result["settled_error"]
                if result["score"] >= max(e["score"] for e in evals):
                    checkpoint(out / "best.pt")
                if cfg.eval.keep_validated:
                    checkpoint(out / "validated" / f"{frames}.pt")
            history.append(row)
            if logger is not None:
                for key, value in row.items():
                    if key not in ("frames", "iteration"):
                        logger.log_scalar(key, value, step=frames)
            if progress is not None:
                progress.update(batch.numel())
                progress.set_postfix(
                    ret=f"{row.get('train/leader/return', float('nan')):.1f}",
                    succ=f"{row.get('train/success', float('nan')):.2f}",
                    eval=f"{evals[-1]['success']:.2f}" if evals else "-",
                )
            if next_ckpt is not None and frames >= next_ckpt:
                next_ckpt += cfg.checkpoint.interval_frames
                checkpoint(out / "checkpoint.pt")
            validates_next = next_eval is not None and (
                frames + cfg.collector.frames_per_batch >= next_eval
            )
            if budget.exhausted(train_time, t_validation if validates_next else 0.0):
                break
            mark = time.perf_counter()
        collector.shutdown()
        if progress is not None:
            progress.close()
        timing = {
            "train_time_s": train_time,
            "frames_per_s": frames / max(train_time, 1e-9),
            "updates_per_s": n_updates / max(t_updates, 1e-9),
            "gradient_updates": n_updates,
            "budget": budget.summary(),
        }
        (out / "timing.json").write_text(json.dumps(timing, indent=2))
    ckpt_path = checkpoint(out / "checkpoint.pt")
    if evals and cfg.eval.use_best and (out / "best.pt").is_file():
        ckpt_path = out / "best.pt"

    # Report: the chosen policy and the classical controller on the evaluation bank.
    t0 = time.perf_counter()
    report = write_report(out, ckpt_path, cfg, history, evals, classical=classical)
    if remaining > 0:
        timing["report_s"] = time.perf_counter() - t0  # the DDPG rows, the renders, the plots
        timing["run_s"] = budget.elapsed_s()
        (out / "timing.json").write_text(json.dumps(timing, indent=2))
        print(f"run: {timing['run_s']:.0f} s ({timing['train_time_s']:.0f} s of training)")
    print(f"report: {report}")


if __name__ == "__main__":
    main()
