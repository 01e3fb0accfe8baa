"""Evaluation on the fixed layout bank (SPEC.md §2, §9), a comparison table and a CLI.

:func:`evaluate` runs a policy for exactly one episode on each of ``num_layouts`` bank layouts,
all of them in one batch (environments and vehicles are tensor dimensions; the only Python loop
runs over time steps), and returns every metric of SPEC.md §9 as a JSON-serialisable dict.
:func:`to_markdown` turns a list of such dicts into a comparison table.

Command line::

    python -m formation.evaluate --policy classical --formation paper-9
    python -m formation.evaluate --checkpoint outputs/run/checkpoint.pt --formation recursive-27 \\
        --shield
    python -m formation.evaluate --checkpoint outputs/run/checkpoint.pt \\
        --formation paper-3 paper-9 --out results.json --markdown results.md \\
        --render plots/ --layout 3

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

A metric without data (no successful episode; no episode reaching ``settle_time``) is ``None``.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
from collections.abc import Mapping, Sequence
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from formation.config import EnvConfig
from formation.env import FormationEnv
from formation.events import Event
from formation.shield import check_shield_options, shielded
from formation.tree import PRESETS, Formation, FormationError, as_formation

__all__ = [
    "evaluate",
    "to_markdown",
    "resolve_policy",
    "LeaderSwap",
    "END_KINDS",
    "parse_env_overrides",
    "main",
]

END_KINDS = {
    "goal": Event.GOAL,
    "obstacle": Event.OBSTACLE,
    "route": Event.ROUTE,
    "vehicle": Event.VEHICLE,
    "out_of_map": Event.OUT_OF_MAP,
    "time_limit": Event.TIME_LIMIT,
}
"""Keys of ``end_rates`` and the root :class:`~formation.events.Event` each one counts."""

GROUPS = ("leader", "followers")


# ---------------------------------------------------------------------------------- policies
def resolve_policy(spec, env: FormationEnv):
    """A policy for ``env`` from a spec.

    Args:
        spec: ``"classical"`` (a :class:`~formation.controllers.ClassicalController` built on
            ``env``, so that it reads ``env``'s obstacles); a path (``str`` or ``Path``) to a
            recipe checkpoint (``.pt``), loaded with :func:`formation.models.load_policy` for
            ``env``'s formation size; a checkpoint already loaded (a mapping with ``"actors"``
            and ``"network"``), likewise; or a policy module (any callable ``td -> td``),
            returned as it is.
        env: the :class:`~formation.env.FormationEnv` the policy will drive.

    Raises:
        FileNotFoundError: a checkpoint path with no file.
        ValueError: a string that is neither ``"classical"`` nor a checkpoint path.
    """
    if isinstance(spec, str | Path):
        text = str(spec)
        if text == "classical":
            from formation.controllers import ClassicalController

            return ClassicalController(env)
        path = Path(text)
        if path.suffix in (".pt", ".pth") or path.exists():
            if not path.is_file():
                raise FileNotFoundError(f"no checkpoint at {path}")
            from formation.models import load_policy

            return load_policy(path, env)
        raise ValueError(f"unknown policy {text!r}: expected 'classical' or a .pt checkpoint path")
    if isinstance(spec, Mapping) and "actors" in spec and "network" in spec:
        from formation.models import load_policy

        return load_policy(spec, env)
    if not callable(spec):
        raise TypeError(
            f"a policy must be 'classical', a checkpoint path or a module, got {spec!r}"
        )
    return spec


class LeaderSwap:
    """A policy whose leader action comes from one policy and follower actions from another.

    For diagnosis: ``LeaderSwap(leader=classical, followers=ddpg)`` measures a learned follower
    policy behind a smooth, obstacle-aware leader, apart from what its own leader does.
    """

    def __init__(self, leader, followers) -> None:
        self.leader, self.followers = leader, followers

    def __call__(self, tensordict):
        action = self.leader(tensordict.clone()).get(("leader", "action"))
        tensordict = self.followers(tensordict)
        tensordict.set(("leader", "action"), action)
        return tensordict


def _policy_label(spec) -> str:
    if isinstance(spec, str | Path):
        text = str(spec)
        return text if text == "classical" else Path(text).stem
    return type(spec).__name__


def _formation_label(formation) -> str:
    if isinstance(formation, str | Path):
        text = str(formation)
        return text if text in PRESETS else Path(text).stem
    if isinstance(formation, Formation):
        return f"custom-{formation.num_vehicles}"
    return "custom"


def _checkpoint_env_config(spec) -> EnvConfig | None:
    """The env config stored in a checkpoint, a path or one already loaded (optional key
    ``"env_config"``), if any."""
    if isinstance(spec, Mapping):
        stored = spec.get("env_config")
    elif isinstance(spec, str | Path) and str(spec) != "classical" and Path(spec).is_file():
        from formation.models import load_checkpoint

        stored = load_checkpoint(spec).get("env_config")
    else:
        return None
    return EnvConfig.from_dict(stored) if isinstance(stored, Mapping) else None


# ---------------------------------------------------------------------------------- rollout
def _run_episodes(policy, env: FormationEnv) -> dict[str, torch.Tensor]:
    """One episode per env, all at once; later episodes are never started.

    Returns stacked per-step records ``[T, B, ...]`` (the state after each step), the first-episode
    mask ``alive [T, B]`` and ``length [B]`` (steps of the first episode).
    """
    b, dev = env.num_envs, env.device
    td = env.reset()
    start = td["leader", "position"][:, 0].clone()  # (B, 2)
    finished = torch.zeros(b, dtype=torch.bool, device=dev)
    length = torch.zeros(b, dtype=torch.int64, device=dev)
    end_event = torch.zeros(b, dtype=torch.int64, device=dev)
    rec: dict[str, list[torch.Tensor]] = {
        "slot_error": [],
        "leader_position": [],
        "leader_reward": [],
        "follower_reward": [],
    }
    terms = {g: {k: [] for k in td[g, "reward_terms"].keys(include_nested=False)} for g in GROUPS}
    for _ in range(env.config.max_steps):
        td = policy(td)
        if finished.any():  # a finished env keeps stepping (masked out): keep its actions sane
            for g in GROUPS:
                a = td.get((g, "action"))
                keep = finished.view(-1, *([1] * (a.ndim - 1)))
                td.set((g, "action"), torch.where(keep, torch.zeros_like(a), a))
        nxt = env.step(td).get("next")
        rec["slot_error"].append(nxt["followers", "slot_error"][..., 0])
        rec["leader_position"].append(nxt["leader", "position"][:, 0])
        rec["leader_reward"].append(nxt["leader", "reward"][..., 0])
        rec["follower_reward"].append(nxt["followers", "reward"][..., 0])
        for g in GROUPS:
            for k in terms[g]:
                terms[g][k].append(nxt[g, "reward_terms", k][..., 0])
        done = nxt["done"].view(b)
        new = done & ~finished
        end_event = torch.where(new, nxt["event"].view(b), end_event)
        length = length + (~finished).long()
        finished = finished | done
        if bool(finished.all()):
            break
        td = nxt
        # a finished env keeps stepping: mark it done for the policy (a shield skips it)
        td.set("done", finished.view_as(td["done"]))
    steps = len(rec["slot_error"])
    out = {k: torch.stack(v) for k, v in rec.items()}
    for g in GROUPS:
        for k, v in terms[g].items():
            out[f"{g}/{k}"] = torch.stack(v)
    out["alive"] = torch.arange(steps, device=dev).unsqueeze(1) < length.unsqueeze(0)
    out["length"] = length
    out["event"] = torch.where(finished, end_event, torch.zeros_like(end_event))
    out["finished"] = finished
    out["start"] = start
    return out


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
    """Runs ``policy`` for one episode on each bank layout and measures SPEC.md §9.

    Args:
        policy: a TorchRL policy (``td -> td`` writing ``("leader", "action")`` ``[B, 1, 1]`` and
            ``("followers", "action")`` ``[B, N, 2]``), or a spec for :func:`resolve_policy`
            (``"classical"``, a checkpoint path), resolved against the evaluation env. It runs
            under deterministic exploration and ``torch.no_grad()``.
        formation: a :class:`~formation.tree.Formation`, a preset name or a formation file.
        config: the env's :class:`~formation.config.EnvConfig` (or a mapping of its fields);
            default: a checkpoint's stored ``"env_config"`` when ``policy`` is a checkpoint (a
            path or a loaded mapping) that has one, else SPEC.md's values. Its training-only
            formation randomisation is turned off (:meth:`~formation.config.EnvConfig.evaluation`).
        num_layouts: number of bank layouts (one env each), default the whole bank
            (``config.eval_bank_size``); more than the bank wraps around.
        bank_offset: first bank layout.
        layouts: ``"bank"`` (the evaluation bank) or ``"validation"`` (other fixed layouts, for
            choosing a checkpoint during training without looking at the bank).
        device: torch device of the env (and of the policy, which must already be there).
        settle_time: the "after settling" statistics use the states with ``t >= settle_time``, s.
        return_episodes: also return per-episode arrays under ``"episodes"``.
        formation_name, policy_name: labels for the table (default: derived from the arguments).
        leader_policy: if given (a policy or a :func:`resolve_policy` spec), it drives the leader
            and ``policy`` only the followers (:class:`LeaderSwap`); the env config still comes
            from ``config`` or ``policy``'s checkpoint.
        shield: ``True`` or a mapping of :class:`~formation.shield.SafetyShield` arguments
            (``horizon_steps``, ``leader_turn_angle``, ``margin``, ``turn_candidates``,
            ``groups``): the policy's
            actions pass that safety shield (the label gains ``+ shield``); ``None``/``False``:
            the policy alone.

    Returns:
        A JSON-serialisable dict: ``formation``, ``policy``, ``num_vehicles``, ``num_followers``,
        ``levels`` (each follower's tree level), ``num_layouts``, ``bank_offset``,
        ``settle_time``, ``dt``, ``max_steps``, ``finished_rate``, ``success_rate``,
        ``end_rates``, ``episode_length_s``, ``time_to_target_s``, ``path_ratio``,
        ``formation_error`` (``overall`` / ``levels`` / ``followers``), ``returns``,
        ``reward_terms``; see the module docstring for the definitions.
    """
    if config is None:
        config = _checkpoint_env_config(policy)
    if config is None:
        config = EnvConfig()
    elif isinstance(config, Mapping):
        config = EnvConfig.from_dict(config)
    config = config.evaluation()  # the formation exactly as given, never a randomised one
    tree = as_formation(formation)
    b = int(num_layouts) if num_layouts is not None else config.eval_bank_size
    if b < 1:
        raise ValueError(f"num_layouts must be >= 1, got {num_layouts!r}")
    env = FormationEnv(
        tree, num_envs=b, obstacles=layouts, bank_offset=bank_offset, config=config, device=device
    )
    module = resolve_policy(policy, env)
    label = policy_name or _policy_label(policy)
    if leader_policy is not None:
        module = LeaderSwap(resolve_policy(leader_policy, env), module)
        label = policy_name or f"{label} (leader: {_policy_label(leader_policy)})"
    plain, module = module, shielded(module, env, shield)
    if module is not plain:
        label = policy_name or f"{label} + shield"
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        rec = _run_episodes(module, env)
    metrics = _metrics(rec, env, settle_time, int(bank_offset))
    result = {
        "formation": formation_name or _formation_label(formation),
        "policy": label,
        "num_vehicles": tree.num_vehicles,
        "num_followers": tree.num_followers,
        "levels": [int(v) for v in tree.levels],
        "num_layouts": b,
        "bank_offset": int(bank_offset),
        "settle_time": float(settle_time),
        "dt": config.dt,
        "max_steps": config.max_steps,
        **metrics["summary"],
    }
    if return_episodes:
        result["episodes"] = metrics["episodes"]
    return result


def _metrics(
    rec: dict[str, torch.Tensor], env: FormationEnv, settle_time: float, bank_offset: int
) -> dict:
    cfg, tree = env.config, env.formation
    bank_size = cfg.eval_bank_size
    alive = rec["alive"]  # [T, B]
    steps, b = alive.shape
    length, event = rec["length"], rec["event"]
    finished = rec["finished"]
    dt = cfg.dt
    time = (torch.arange(steps, device=alive.device, dtype=torch.float32) + 1) * dt  # [T]

    # ---- ends
    success = event == Event.GOAL
    end_rates = {k: float((event == code).float().mean()) for k, code in END_KINDS.items()}

    # ---- formation error per (episode, follower): [B, N]
    err = rec["slot_error"]  # [T, B, N]
    d = env.slot_distance.to(err)  # [N]
    m = alive.unsqueeze(-1).expand_as(err)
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


def _nan_to_none(x: torch.Tensor) -> list:
    return [[None if math.isnan(v) else v for v in row] for row in x.tolist()]


# ---------------------------------------------------------------------------------- table
def _pct(x: float | None, digits: int = 1) -> str:
    return "–" if x is None else f"{100 * x:.{digits}f} %"


def _num(x: float | None, digits: int = 1, unit: str = "") -> str:
    return "–" if x is None else f"{x:.{digits}f}{unit}"


def to_markdown(results: Sequence[Mapping]) -> str:
    """A comparison table of :func:`evaluate` results, one row per (policy, formation).

    Columns: success rate; each end kind (obstacle, route, vehicle, out of map, time limit);
    slot error mean / max / after settling as % of the slot distance (after settling also in m);
    the after-settling error per tree level (% of d); time to target (s); leader path ratio;
    returns per group.
    """
    header = [
        "policy",
        "formation",
        "layouts",
        "success",
        "obstacle",
        "route",
        "vehicle",
        "out of map",
        "time limit",
        "err mean (% d)",
        "err max (% d)",
        "err settled (% d / m)",
        "settled per level (% d)",
        "time to target (s)",
        "path ratio",
        "return L",
        "return F",
    ]
    rows = []
    for r in results:
        ends = r["end_rates"]
        fe = r["formation_error"]
        overall = fe["overall"]
        levels = ", ".join(
            f"L{lv} {_pct(s['settled_rel'])}"
            for lv, s in sorted(fe["levels"].items(), key=lambda kv: int(kv[0]))
        )
        rows.append(
            [
                str(r.get("policy", "?")),
                f"{r['formation']} ({r['num_vehicles']})",
                str(r["num_layouts"]),
                _pct(r["success_rate"], 0),
                _pct(ends["obstacle"], 0),
                _pct(ends["route"], 0),
                _pct(ends["vehicle"], 0),
                _pct(ends["out_of_map"], 0),
                _pct(ends["time_limit"], 0),
                _pct(overall["mean_rel"]),
                _pct(overall["max_rel"]),
                f"{_pct(overall['settled_rel'])} / {_num(overall['settled_m'], 2, ' m')}",
                levels,
                _num(r["time_to_target_s"], 1),
                _num(r["path_ratio"], 3),
                _num(r["returns"]["leader"], 1),
                _num(r["returns"]["followers"], 1),
            ]
        )
    lines = ["| " + " | ".join(header) + " |", "|" + "|".join("---" for _ in header) + "|"]
    lines += ["| " + " | ".join(row) + " |" for row in rows]
    return "\n".join(lines) + "\n"


# ---------------------------------------------------------------------------------- CLI
def parse_env_overrides(items: Sequence[str]) -> dict:
    """``["KEY=VALUE", ...]`` as a mapping of :class:`~formation.config.EnvConfig` fields, each
    VALUE read as YAML (``0``, ``2.5``, ``true``, ``[0, 100]``). Raises ``ValueError`` naming an
    item without ``=``, with an empty key, a key given twice or a VALUE that is not YAML; the
    keys and the types are checked by :meth:`~formation.config.EnvConfig.replace`."""
    import yaml

    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{item!r} is not KEY=VALUE")
        if key in out:
            raise ValueError(f"{key!r} is given twice")
        try:
            out[key] = yaml.safe_load(text)
        except yaml.YAMLError as err:
            problem = getattr(err, "problem", None) or str(err)
            raise ValueError(f"{item!r}: the value is not YAML ({problem})") from None
    return out


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(
        prog="python -m formation.evaluate",
        description="Evaluate a policy on the fixed obstacle bank (SPEC.md §9).",
    )
    which = p.add_mutually_exclusive_group(required=True)
    which.add_argument("--checkpoint", type=Path, help="a recipe checkpoint (.pt)")
    which.add_argument("--policy", choices=["classical"], help="a built-in controller")
    p.add_argument(
        "--leader-policy",
        help="drive the leader with this policy instead ('classical' or a checkpoint path)",
    )
    p.add_argument(
        "--shield",
        action="store_true",
        help="run the policy behind the safety shield (formation.shield.SafetyShield)",
    )
    p.add_argument("--shield-horizon-steps", type=int, help="with --shield (default 3)")
    p.add_argument("--shield-leader-turn-angle", type=float, help="rad (default 0.6)")
    p.add_argument("--shield-margin", type=float, help="m (default 1.0)")
    p.add_argument("--shield-turn-candidates", type=int, help="(default 9)")
    p.add_argument(
        "--formation",
        nargs="+",
        default=["paper-3"],
        help=f"preset(s) ({', '.join(sorted(PRESETS))}) or YAML/JSON formation file(s)",
    )
    p.add_argument("--num-layouts", type=int, default=None, help="default: the whole bank")
    p.add_argument("--bank-offset", type=int, default=0)
    p.add_argument("--settle-time", type=float, default=20.0, help="s")
    p.add_argument("--max-steps", type=int, default=None, help="override the episode limit")
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="KEY=VALUE",
        help="an EnvConfig field of the evaluation env, on top of the checkpoint's (VALUE is "
        "read as YAML); repeatable, e.g. --env min_obstacles=0 --env max_obstacles=0 for "
        "layouts without discs. The training-only randomisation stays off",
    )
    p.add_argument("--device", default="cpu")
    p.add_argument(
        "--out", type=Path, help="write the results as JSON (a list, one entry per formation)"
    )
    p.add_argument("--markdown", type=Path, help="write the table as Markdown")
    p.add_argument("--episodes", action="store_true", help="include per-episode arrays in JSON")
    p.add_argument(
        "--render", type=Path, metavar="DIR", help="write a PNG and a GIF of one episode"
    )
    p.add_argument("--layout", type=int, default=0, help="bank layout rendered with --render")
    p.add_argument("--fps", type=int, default=10)
    p.add_argument("--stride", type=int, default=2, help="render every stride-th step")
    p.add_argument("--threads", type=int, default=None, help="torch.set_num_threads")
    return p


def main(argv: Sequence[str] | None = None) -> int:
    parser = _parser()
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.checkpoint is not None:
        if not args.checkpoint.is_file():
            parser.error(f"no checkpoint at {args.checkpoint}")
        spec: str | Path = args.checkpoint
    else:
        spec = args.policy
    if args.num_layouts is not None and args.num_layouts < 1:
        parser.error("--num-layouts must be >= 1")
    if args.leader_policy is not None and args.render is not None:
        parser.error("--render draws the policy alone: leave out --leader-policy")
    shield = None
    options = {
        "horizon_steps": args.shield_horizon_steps,
        "leader_turn_angle": args.shield_leader_turn_angle,
        "margin": args.shield_margin,
        "turn_candidates": args.shield_turn_candidates,
    }
    options = {k: v for k, v in options.items() if v is not None}
    if options and not args.shield:
        flags = ", ".join("--shield-" + k.replace("_", "-") for k in options)
        parser.error(f"{flags} without --shield")
    if args.shield:
        try:
            shield = check_shield_options(**options)
        except ValueError as err:
            parser.error(f"--shield: {err}")
    formations = []
    for name in args.formation:
        try:
            formations.append((name, as_formation(name)))
        except FormationError as err:
            parser.error(f"--formation {name}: {err}")
        except FileNotFoundError:
            parser.error(f"--formation {name}: no such file")
    try:
        config = _checkpoint_env_config(spec) or EnvConfig()
    except (ValueError, RuntimeError) as err:
        parser.error(f"--checkpoint {args.checkpoint}: {err}")
    try:
        overrides = parse_env_overrides(args.env)
    except ValueError as err:
        parser.error(f"--env: {err}")
    if args.max_steps is not None:
        if "max_steps" in overrides:
            parser.error("--max-steps and --env max_steps=... both given")
        overrides["max_steps"] = args.max_steps
    try:
        config = config.replace(**overrides)
    except (TypeError, ValueError) as err:
        parser.error(f"--env: {err}")

    results = []
    for label, tree in formations:
        name = label if label in PRESETS else Path(label).stem
        try:
            results.append(
                evaluate(
                    spec,
                    tree,
                    config=config,
                    num_layouts=args.num_layouts,
                    bank_offset=args.bank_offset,
                    device=args.device,
                    settle_time=args.settle_time,
                    return_episodes=args.episodes,
                    formation_name=name,
                    leader_policy=args.leader_policy,
                    shield=shield,
                )
            )
        except (ValueError, RuntimeError, KeyError) as err:
            print(f"error: evaluating {spec} on {label}: {err}", file=sys.stderr)
            return 1
    table = to_markdown(results)
    print(table, end="")
    if args.out is not None:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(results, indent=2) + "\n")
    if args.markdown is not None:
        args.markdown.parent.mkdir(parents=True, exist_ok=True)
        args.markdown.write_text(table)
    if args.render is not None:
        from formation.render import animate, plot_trajectories, record_episode

        args.render.mkdir(parents=True, exist_ok=True)
        for label, tree in formations:
            name = label if label in PRESETS else Path(label).stem
            episode = record_episode(
                spec,
                {"formation": tree, "config": config, "device": args.device},
                args.layout,
                shield=shield,
            )
            label = _policy_label(spec) + ("_shield" if shield else "")
            stem = args.render / f"{label}_{name}_layout{args.layout}"
            plot_trajectories(episode, stem.with_suffix(".png"))
            animate(episode, stem.with_suffix(".gif"), fps=args.fps, stride=args.stride)
            print(f"wrote {stem}.png and {stem}.gif ({Event(episode['event']).name.lower()})")
    return 0


if __name__ == "__main__":
    sys.exit(main())
