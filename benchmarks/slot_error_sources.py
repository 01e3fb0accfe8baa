"""Where the settled slot error comes from: near obstacles, after a parent's turn, or in the open.

    python benchmarks/slot_error_sources.py --checkpoint outputs/<run>/checkpoint.pt
    python benchmarks/slot_error_sources.py --checkpoint <run> --policy classical

Drives one episode per bank layout (``--num-layouts``) with the deterministic policy, in the
checkpoint's evaluation physics (the classical controller: with the checkpoint's full leader
steering, as in the recipe's report), and sorts every follower's slot error after the settling
time (20 s, as the settled error of :func:`~formation.evaluation.harness.evaluate`) into four
situations, first match wins:

- ``slot in an obstacle``: the follower is within ``--near`` m of a disc's surface and its slot
  within ``--slot-near`` m of one (or inside): no follower can hold that slot;
- ``near an obstacle``: within ``--near`` m of a disc's surface, its slot clear;
- ``after a parent's turn``: in the open, and its parent changed its turn rate by more than
  ``--jerk`` rad/s from one step to the next within the last ``--window`` steps;
- ``open, parent steady``: the rest.

Prints, per formation, a first line with the mean over all settled samples (m, which weighs
long episodes more than the evaluation's settled error, a mean of per-episode means), the
leader's mean ``|omega_t - omega_{t-1}|`` over the same steps (rad/s), the settled error as a
share of d (as :func:`~formation.evaluation.harness.evaluate` reports it) and its floor, the
part no follower could avoid on these slot paths (the settled mean of how deep its slot lies
inside a disc grown by the vehicle radius, / d); then, per situation, the share of the settled
samples, their mean error (m) and their share of the settled error. ``--out`` also writes them as
JSON; ``--env GROUP.KEY=VALUE`` (repeatable) sets an :class:`~formation.config.EnvConfig`
field of the evaluation env, as in ``python -m formation.evaluate`` (``--env
obstacles.min_obstacles=0 --env obstacles.max_obstacles=0``: layouts without discs). A
diagnostic, not a test.
"""

from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from formation.evaluation.cli import parse_env_overrides  # noqa: E402
from formation.evaluation.policies import resolve_policy  # noqa: E402
from formation.models import CheckpointError, checkpoint_env_config  # noqa: E402
from formation.sim.env import FormationEnv  # noqa: E402
from formation.sim.sensing import obstacle_offsets  # noqa: E402

SITUATIONS = (
    "slot in an obstacle",
    "near an obstacle",
    "after a parent's turn",
    "open, parent steady",
)


def surface_gap(points: torch.Tensor, obstacles: torch.Tensor) -> torch.Tensor:
    """``(B, N)`` distance from each point ``(B, N, 2)`` to the nearest disc surface of its
    env's ``obstacles`` ``(B, M, 3)`` (x, y, radius), m; negative inside a disc."""
    return (obstacle_offsets(points, obstacles).distance - obstacles[:, None, :, 2]).amin(-1)


def error_sources(
    policy,
    env: FormationEnv,
    *,
    settle_time: float = 20.0,
    near: float = 25.0,
    slot_near: float = 3.0,
    jerk: float = 0.1,
    window: int = 10,
) -> dict[str, dict[str, float]]:
    """Runs one episode per env of ``env`` and sorts the settled slot errors by situation.

    Returns:
        ``{situation: {"samples": count, "error_sum_m": sum of the errors, m}}`` over every
        (step after ``settle_time``, running episode, follower), and under ``"leader"``
        ``{"steps": count, "turn_change_sum": sum of |omega_t - omega_{t-1}|, rad/s}`` over
        the same (step, running episode) pairs. Under ``"floor"``, averaged over (episode,
        follower) as :func:`~formation.evaluation.harness.evaluate` averages the settled
        error:
        ``{"settled_rel": the settled error / d, "floor_rel": the settled mean of how deep the
        follower's slot lies inside a disc grown by the vehicle radius, / d}``: a follower
        whose slot is that deep in a disc is at least that far from it, so ``floor_rel`` is
        the part of ``settled_rel`` that no follower could avoid on these slot paths.
    """
    cfg = env.config
    parent = env.parent_index  # (N,) vehicle index of each follower's parent
    b, n = env.num_envs, env.num_vehicles
    settle = round(settle_time / cfg.world.dt)
    since_jerk = torch.full((b, n), window, dtype=torch.int64)
    finished = torch.zeros(b, dtype=torch.bool)
    sums = {s: [0, 0.0] for s in SITUATIONS}
    leader = [0, 0.0]
    steps = torch.zeros(b, 1)  # settled steps of each episode
    error_sum = torch.zeros(b, n - 1)  # m, per (episode, follower)
    depth_sum = torch.zeros(b, n - 1)  # m
    td = env.reset()
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        last_turn = env.turn_rate.clone()
        for step in range(cfg.world.max_steps):
            nxt = env.step(policy(td))["next"]
            change = (env.turn_rate - last_turn).abs()  # (B, n), rad/s
            since_jerk = torch.where(change > jerk, 0, since_jerk + 1)
            last_turn = env.turn_rate.clone()
            if step + 1 >= settle:  # the step's time is (step + 1) dt
                error = nxt["followers", "slot_error"][..., 0]  # (B, N), m
                running = (~finished).unsqueeze(-1).expand_as(error)
                close = surface_gap(env.position[:, 1:], env.obstacles) < near
                slot_gap = surface_gap(nxt["followers", "slot"], env.obstacles)  # (B, N), m
                slot_blocked = slot_gap < slot_near
                turned = since_jerk[:, parent] < window
                masks = (
                    close & slot_blocked,
                    close & ~slot_blocked,
                    ~close & turned,
                    ~close & ~turned,
                )
                depth = (cfg.vehicles.vehicle_radius - slot_gap).clamp_min(
                    0
                )  # into the grown disc, m
                steps += running[:, :1]
                error_sum += error * running
                depth_sum += depth * running
                leader[0] += int((~finished).sum())
                leader[1] += float(change[~finished, 0].sum())
                for situation, mask in zip(SITUATIONS, masks, strict=True):
                    mask = mask & running
                    sums[situation][0] += int(mask.sum())
                    sums[situation][1] += float(error[mask].sum())
            finished |= nxt["done"].view(-1)
            if bool(finished.all()):
                break
            td = nxt
    out = {s: {"samples": c, "error_sum_m": e} for s, (c, e) in sums.items()}
    out["leader"] = {"steps": leader[0], "turn_change_sum": leader[1]}
    d = torch.tensor([f.distance for f in env.formation.followers])
    settled = steps[:, 0] > 0
    out["floor"] = {
        "settled_rel": float((error_sum[settled] / steps[settled] / d).mean()),
        "floor_rel": float((depth_sum[settled] / steps[settled] / d).mean()),
    }
    return out


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", type=Path, required=True, help="a recipe checkpoint")
    p.add_argument("--policy", choices=["checkpoint", "classical"], default="checkpoint")
    p.add_argument(
        "--formations", nargs="+", default=["paper-3", "paper-5", "paper-9", "recursive-27"]
    )
    p.add_argument("--num-layouts", type=int, default=100)
    p.add_argument("--near", type=float, default=25.0, help="m from a disc's surface")
    p.add_argument("--slot-near", type=float, default=3.0, help="m from the slot to a surface")
    p.add_argument("--jerk", type=float, default=0.1, help="rad/s change of turn rate in a step")
    p.add_argument("--window", type=int, default=10, help="steps a parent's turn counts")
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", type=Path)
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="GROUP.KEY=VALUE",
        help="an EnvConfig field, e.g. obstacles.min_obstacles=0",
    )
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if min(args.near, args.jerk) <= 0 or args.window < 1 or args.num_layouts < 1:
        p.error("--near and --jerk must be > 0, --window and --num-layouts >= 1")
    try:
        config = checkpoint_env_config(args.checkpoint)
    except CheckpointError as err:
        p.error(str(err))
    if config is None:
        p.error(f"checkpoint {args.checkpoint}: holds no env_config")
    config = config.evaluation()
    try:
        config = config.replace(**parse_env_overrides(args.env))
    except (TypeError, ValueError) as err:
        p.error(f"--env: {err}")
    spec = str(args.checkpoint)
    if args.policy == "classical":
        config, spec = config.full_leader_steering(), "classical"
    rows = []
    for name in args.formations:
        env = FormationEnv(name, num_envs=args.num_layouts, obstacles="bank", config=config)
        sources = error_sources(
            resolve_policy(spec, env),
            env,
            near=args.near,
            slot_near=args.slot_near,
            jerk=args.jerk,
            window=args.window,
        )
        parts = [sources[s] for s in SITUATIONS]
        samples = sum(v["samples"] for v in parts)
        total = sum(v["error_sum_m"] for v in parts)
        lead = sources["leader"]
        floor = sources["floor"]
        print(
            f"{args.policy} {name}: settled slot error {total / max(samples, 1):.3f} m, the"
            f" leader's mean |dw| {lead['turn_change_sum'] / max(lead['steps'], 1):.4f} rad/s;"
            f" {100 * floor['settled_rel']:.1f} % of d, of which slots in discs"
            f" {100 * floor['floor_rel']:.2f} %"
        )
        for situation in SITUATIONS:
            v = sources[situation]
            mean = v["error_sum_m"] / max(v["samples"], 1)
            share = 100 * v["samples"] / max(samples, 1)
            part = 100 * v["error_sum_m"] / max(total, 1e-9)
            print(
                f"  {situation:22s} samples {share:5.1f} %  mean {mean:6.2f} m"
                f"  share of the error {part:5.1f} %"
            )
        rows.append({"formation": name, "policy": args.policy, "sources": sources})
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
