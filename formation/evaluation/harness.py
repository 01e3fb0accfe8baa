"""Evaluation on the fixed layout bank (docs/task.md, *Obstacle layouts and the evaluation
bank*) and its metrics.

:func:`evaluate` runs a policy for exactly one episode on each of ``num_layouts`` bank layouts,
all of them in one batch (:func:`~formation.evaluation.rollout.run_episodes`), and returns every
metric below as a JSON-serialisable dict. :func:`~formation.evaluation.tables.to_markdown`
turns a list of such dicts into a comparison table; ``python -m formation.evaluate``
(:mod:`formation.evaluation.cli`) does both from the command line.

Metric definitions (all over the first episode of every env; "time" counts the states *after*
each step, ``t = dt, 2 dt, ..., T dt``, so the reset state is not counted):

- ``success_rate``: share of episodes whose root event is ``GOAL`` (the leader reached the target
  and no vehicle collided). ``end_rates``: share of episodes per root event (``goal``,
  ``obstacle``, ``route``, ``vehicle``, ``out_of_map``, ``time_limit``); they sum to 1 over the
  finished episodes (every episode finishes by ``max_steps``).
- ``formation_error``: the slot error ``|p*_j - p_j|`` (m) and the same divided by the slot
  distance ``d_j`` (``*_rel``, a fraction; the table shows %). Per (episode, follower): its mean
  over the episode, its max over the episode, and its mean over the states with
  ``t >= settle_time`` (episodes shorter than that have no settled value and are left out).
  Aggregated as the mean over (episode, follower) pairs, overall (``"overall"``), per tree level
  (``"levels"``, keyed by the level as a string: ``"1"`` for the leader's followers) and per
  follower (``"followers"``, keyed by name). ``worst_m`` / ``worst_rel`` is the largest error
  seen at any state. ``settled_episodes`` is how many episodes reached ``settle_time``.
- ``time_to_target_s``: mean episode duration of the successful episodes, s.
  ``path_ratio``: mean over successful episodes of the leader's path length (sum of its chords)
  divided by the straight-line distance from its start to the target centre (a straight run
  ends ``target_radius`` short of the centre, so it scores slightly below 1).
- ``returns``: per group, the mean over episodes of the per-vehicle sum of rewards, averaged over
  the group's vehicles; ``reward_terms``: the same for each named reward term.
- with failures (``config.disturbances.failures``): a failed follower's slot error counts only
  until it fails; ``failures`` holds ``failed_per_episode`` and ``hit_failed_rate`` (the share
  of episodes in which a vehicle came into contact with a failed one).

A metric without data (no successful episode; no episode reaching ``settle_time``) is ``None``.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch

from formation.config import EnvConfig
from formation.control.shield import shielded
from formation.evaluation.policies import (
    LeaderSwap,
    formation_label,
    policy_label,
    resolve_policy,
    spec_env_config,
)
from formation.evaluation.rollout import run_episodes
from formation.sim.env import FormationEnv
from formation.sim.events import Event
from formation.tree import Formation, as_formation

__all__ = ["evaluate", "END_KINDS"]

END_KINDS = {
    "goal": Event.GOAL,
    "obstacle": Event.OBSTACLE,
    "route": Event.ROUTE,
    "vehicle": Event.VEHICLE,
    "out_of_map": Event.OUT_OF_MAP,
    "time_limit": Event.TIME_LIMIT,
}
"""Keys of ``end_rates`` and the root :class:`~formation.sim.events.Event` each one counts."""

GROUPS = ("leader", "followers")


# ---------------------------------------------------------------------------------- metrics
def _masked_mean(x: torch.Tensor, mask: torch.Tensor, dim: int) -> torch.Tensor:
    """Mean of ``x`` over ``dim`` where ``mask``; NaN where no entry counts."""
    m = mask.to(x.dtype)
    count = m.sum(dim)
    total = (x * m).sum(dim)
    return torch.where(count > 0, total / count.clamp_min(1), torch.full_like(total, math.nan))


def _nanmean(x: torch.Tensor) -> float | None:
    x = x[~torch.isnan(x)]
    return float(x.mean()) if x.numel() else None


def _error_summary(per: dict[str, torch.Tensor], select: torch.Tensor | slice) -> dict:
    """Aggregates per-(episode, follower) statistics ``[B, N]`` over episodes and the selected
    followers."""
    out = {}
    for key in ("mean", "max", "settled"):
        out[f"{key}_m"] = _nanmean(per[key][:, select])
        out[f"{key}_rel"] = _nanmean(per[f"{key}_rel"][:, select])
    worst = per["max"][:, select]
    worst_rel = per["max_rel"][:, select]
    out["worst_m"] = float(worst.max()) if worst.numel() else None
    out["worst_rel"] = float(worst_rel.max()) if worst_rel.numel() else None
    return out


def evaluate(
    policy,
    formation: Formation | str = "paper-3",
    *,
    config: EnvConfig | Mapping | None = None,
    num_layouts: int | None = None,
    bank_offset: int = 0,
    layouts: str = "bank",
    device: torch.device | str = "cpu",
    settle_time: float = 20.0,
    return_episodes: bool = False,
    formation_name: str | None = None,
    policy_name: str | None = None,
    leader_policy=None,
    shield: bool | Mapping | None = None,
) -> dict:
    """Runs ``policy`` for one episode on each bank layout and measures it (module docstring).

    Args:
        policy: a TorchRL policy (``td -> td`` writing ``("leader", "action")`` ``[B, 1, 1]``
            and ``("followers", "action")`` ``[B, N, 2]``), or a spec for
            :func:`~formation.evaluation.policies.resolve_policy` (``"classical"``, a
            checkpoint path), resolved against the evaluation env. It runs under deterministic
            exploration and ``torch.no_grad()``.
        formation: a :class:`~formation.tree.Formation`, a preset name or a formation file.
        config: the env's :class:`~formation.config.EnvConfig` (or a mapping of its fields);
            default: a checkpoint's stored ``"env_config"`` when ``policy`` is a checkpoint (a
            path or a loaded mapping) that has one, else the task's defaults. Its training-only
            formation randomisation is turned off (:meth:`~formation.config.EnvConfig.evaluation`).
        num_layouts: number of bank layouts (one env each), default the whole bank
            (``config.obstacles.eval_bank_size``); more than the bank wraps around.
        bank_offset: first bank layout.
        layouts: ``"bank"`` (the evaluation bank) or ``"validation"`` (other fixed layouts, for
            choosing a checkpoint during training without looking at the bank).
        device: torch device of the env (and of the policy, which must already be there).
        settle_time: the "after settling" statistics use the states with ``t >= settle_time``, s.
        return_episodes: also return per-episode arrays under ``"episodes"``.
        formation_name, policy_name: labels for the table (default: derived from the arguments).
        leader_policy: if given (a policy or a spec), it drives the leader and ``policy`` only
            the followers (:class:`~formation.evaluation.policies.LeaderSwap`); the env config
            still comes from ``config`` or ``policy``'s checkpoint.
        shield: ``True`` or a mapping of :class:`~formation.control.shield.SafetyShield`
            arguments (``horizon_steps``, ``leader_turn_angle``, ``margin``,
            ``turn_candidates``, ``groups``): the policy's actions pass that safety shield (the
            label gains ``+ shield``); ``None``/``False``: the policy alone.

    Returns:
        A JSON-serialisable dict: ``formation``, ``policy``, ``num_vehicles``, ``num_followers``,
        ``levels`` (each follower's tree level), ``num_layouts``, ``bank_offset``,
        ``settle_time``, ``dt``, ``max_steps``, ``finished_rate``, ``success_rate``,
        ``end_rates``, ``episode_length_s``, ``time_to_target_s``, ``path_ratio``,
        ``formation_error`` (``overall`` / ``levels`` / ``followers``), ``returns``,
        ``reward_terms``; see the module docstring for the definitions.
    """
    if config is None:
        config = spec_env_config(policy)
    if config is None:
        config = EnvConfig()
    elif isinstance(config, Mapping):
        config = EnvConfig.from_dict(config)
    config = config.evaluation()  # the formation exactly as given, never a randomised one
    tree = as_formation(formation)
    b = int(num_layouts) if num_layouts is not None else config.obstacles.eval_bank_size
    if b < 1:
        raise ValueError(f"num_layouts must be >= 1, got {num_layouts!r}")
    env = FormationEnv(
        tree, num_envs=b, obstacles=layouts, bank_offset=bank_offset, config=config, device=device
    )
    module = resolve_policy(policy, env)
    label = policy_name or policy_label(policy)
    if leader_policy is not None:
        module = LeaderSwap(resolve_policy(leader_policy, env), module)
        label = policy_name or f"{label} (leader: {policy_label(leader_policy)})"
    plain, module = module, shielded(module, env, shield)
    if module is not plain:
        label = policy_name or f"{label} + shield"
    rec = run_episodes(module, env)
    metrics = _metrics(rec, env, settle_time, int(bank_offset))
    result = {
        "formation": formation_name or formation_label(formation),
        "policy": label,
        "num_vehicles": tree.num_vehicles,
        "num_followers": tree.num_followers,
        "levels": [int(v) for v in tree.levels],
        "num_layouts": b,
        "bank_offset": int(bank_offset),
        "settle_time": float(settle_time),
        "dt": config.world.dt,
        "max_steps": config.world.max_steps,
        **metrics["summary"],
    }
    if return_episodes:
        result["episodes"] = metrics["episodes"]
    return result


def _metrics(
    rec: dict[str, torch.Tensor], env: FormationEnv, settle_time: float, bank_offset: int
) -> dict:
    cfg, tree = env.config, env.formation
    bank_size = cfg.obstacles.eval_bank_size
    alive = rec["alive"]  # [T, B]
    steps, b = alive.shape
    length, event = rec["length"], rec["event"]
    finished = rec["finished"]
    dt = cfg.world.dt
    time = (torch.arange(steps, device=alive.device, dtype=torch.float32) + 1) * dt  # [T]

    # ---- ends
    success = event == Event.GOAL
    end_rates = {k: float((event == code).float().mean()) for k, code in END_KINDS.items()}

    # ---- formation error per (episode, follower): [B, N]
    err = rec["slot_error"]  # [T, B, N]
    d = env.slot_distance.to(err)  # [N]
    m = alive.unsqueeze(-1).expand_as(err)
    if "failed" in rec:  # a failed follower's error no longer counts
        m = m & ~rec["failed"]
    settled_mask = m & (time >= settle_time - 1e-6).view(-1, 1, 1)
    per = {
        "mean": _masked_mean(err, m, 0),
        "max": torch.where(m, err, torch.full_like(err, -math.inf)).amax(0),
        "settled": _masked_mean(err, settled_mask, 0),
    }
    for k in list(per):
        per[f"{k}_rel"] = per[k] / d
    levels = tree.levels.to(err.device)
    by_level = {
        str(int(lv)): _error_summary(per, (levels == lv).nonzero().flatten())
        for lv in torch.unique(levels)
    }
    by_follower = {
        f.name: _error_summary(per, torch.tensor([j])) for j, f in enumerate(tree.followers)
    }
    settled_episodes = int((length.to(torch.float32) * dt >= settle_time - 1e-6).sum())

    # ---- leader path
    pos = torch.cat((rec["start"].unsqueeze(0), rec["leader_position"]), dim=0)  # [T+1, B, 2]
    chord = torch.linalg.vector_norm(pos[1:] - pos[:-1], dim=-1)  # [T, B]
    path_length = (chord * alive).sum(0)
    straight = torch.linalg.vector_norm(env.target.to(pos) - rec["start"], dim=-1)
    path_ratio = path_length / straight
    duration = length.to(torch.float32) * dt

    # ---- returns and reward terms: per-vehicle episode sums [B, n_group]
    af = alive.unsqueeze(-1).float()
    ret = {
        "leader": (rec["leader_reward"] * af).sum(0),
        "followers": (rec["follower_reward"] * af).sum(0),
    }
    term_sums = {g: {} for g in GROUPS}
    for key, value in rec.items():
        if "/" in key:
            g, name = key.split("/", 1)
            term_sums[g][name] = (value * af).sum(0)

    def success_mean(x: torch.Tensor) -> float | None:
        return float(x[success].mean()) if bool(success.any()) else None

    summary = {
        "finished_rate": float(finished.float().mean()),
        "success_rate": float(success.float().mean()),
        "end_rates": end_rates,
        "episode_length_s": float(duration.mean()),
        "time_to_target_s": success_mean(duration),
        "path_ratio": success_mean(path_ratio),
        "formation_error": {
            "overall": _error_summary(per, slice(None)),
            "levels": by_level,
            "followers": by_follower,
            "settled_episodes": settled_episodes,
        },
        "returns": {g: float(ret[g].mean()) for g in GROUPS},
        **_failure_summary(rec, alive),
        "reward_terms": {g: {k: float(v.mean()) for k, v in term_sums[g].items()} for g in GROUPS},
    }
    names = [Event(int(c)).name.lower() for c in event.tolist()]
    episodes = {
        "layout": [(bank_offset + i) % bank_size for i in range(b)],
        "event": names,
        "success": success.tolist(),
        "length_steps": length.tolist(),
        "duration_s": duration.tolist(),
        "path_length_m": path_length.tolist(),
        "path_ratio": path_ratio.tolist(),
        "slot_error_mean_m": _nan_to_none(per["mean"]),
        "slot_error_max_m": _nan_to_none(per["max"]),
        "slot_error_settled_m": _nan_to_none(per["settled"]),
        "return_leader": ret["leader"].mean(-1).tolist(),
        "return_followers": ret["followers"].mean(-1).tolist(),
    }
    return {"summary": summary, "episodes": episodes}


def _failure_summary(rec: dict[str, torch.Tensor], alive: torch.Tensor) -> dict:
    """``{"failures": {...}}`` with failures (``config.disturbances.failures``), else ``{}``:
    ``failed_per_episode`` (followers out by the episode's end, mean), ``hit_failed_rate``
    (share of episodes in which a vehicle came into contact with a failed one)."""
    if "failed" not in rec:
        return {}
    steps = alive.sum(0).clamp_min(1) - 1  # each episode's last step
    last = rec["failed"].gather(0, steps.view(1, -1, 1).expand(1, -1, rec["failed"].shape[-1]))
    hit = (rec["failed_hit"] & alive).any(0)
    return {
        "failures": {
            "failed_per_episode": float(last[0].sum(-1).float().mean()),
            "hit_failed_rate": float(hit.float().mean()),
        }
    }


def _nan_to_none(x: torch.Tensor) -> list:
    return [[None if math.isnan(v) else v for v in row] for row in x.tolist()]
