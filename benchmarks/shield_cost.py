"""Cost and effect of the safety shield (:class:`formation.control.shield.SafetyShield`) on
evaluation.

    python benchmarks/shield_cost.py --checkpoint outputs/<run>/checkpoint.pt
    python benchmarks/shield_cost.py --policy classical --formations paper-9 --threads 1
    python benchmarks/shield_cost.py --checkpoint <run> --layouts validation \
        --formations recursive-27 --shield '{}' '{"horizon_steps": 2}' '{"margin": 0.0}'

For each formation: one :func:`~formation.evaluation.harness.evaluate` over ``--num-layouts``
layouts of the bank (or the validation layouts) without the shield and with each ``--shield``
option set (JSON of :class:`~formation.control.shield.SafetyShield`'s options; default: its
defaults), in the checkpoint's physics (the classical controller: the defaults of
``docs/task.md``, or the checkpoint's with ``--checkpoint`` too, with its full leader steering
as in the recipe's report). Prints the wall time (best of ``--repeats``), the success rate, how
the episodes ended and the settled slot error per tree level; ``--out`` also writes them as
JSON. Not a test; run it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from formation.config import EnvConfig  # noqa: E402
from formation.evaluation.harness import evaluate  # noqa: E402
from formation.models import load_checkpoint  # noqa: E402


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=" ".join(__doc__.split("\n\n")[0].split()))
    p.add_argument("--checkpoint", type=Path, help="a recipe checkpoint (its physics)")
    p.add_argument("--policy", choices=["checkpoint", "classical"], default="checkpoint")
    p.add_argument(
        "--formations", nargs="+", default=["paper-3", "paper-5", "paper-9", "recursive-27"]
    )
    p.add_argument("--num-layouts", type=int, default=100)
    p.add_argument("--layouts", choices=["bank", "validation"], default="bank")
    p.add_argument(
        "--shield", nargs="+", default=["{}"], help="SafetyShield options as JSON, one per set"
    )
    p.add_argument("--repeats", type=int, default=1)
    p.add_argument("--threads", type=int, default=None)
    p.add_argument("--out", type=Path)
    args = p.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.policy == "checkpoint" and args.checkpoint is None:
        p.error("--checkpoint is needed unless --policy classical")
    physics = None
    if args.checkpoint is not None:
        if not args.checkpoint.is_file():
            p.error(f"no checkpoint at {args.checkpoint}")
        physics = EnvConfig.from_dict(load_checkpoint(args.checkpoint)["env_config"])
    spec = str(args.checkpoint) if args.policy == "checkpoint" else "classical"
    if spec == "classical" and physics is not None:
        physics = physics.full_leader_steering()
    try:
        variants = [None] + [json.loads(text) for text in args.shield]
    except json.JSONDecodeError as err:
        p.error(f"--shield: {err}")
    rows = []
    for name in args.formations:
        for shield in variants:
            best, result = float("inf"), None
            for _ in range(args.repeats):
                t = time.perf_counter()
                result = evaluate(
                    spec,
                    name,
                    config=physics,
                    num_layouts=args.num_layouts,
                    layouts=args.layouts,
                    shield=shield,
                )
                best = min(best, time.perf_counter() - t)
            ends = {k: round(v, 3) for k, v in result["end_rates"].items() if v}
            error = result["formation_error"]
            levels = {k: v["settled_rel"] for k, v in sorted(error["levels"].items())}
            row = {
                "formation": name,
                "shield": shield,
                "seconds": round(best, 3),
                "success_rate": result["success_rate"],
                "end_rates": ends,
                "settled_rel": error["overall"]["settled_rel"],
                "settled_rel_levels": levels,
            }
            rows.append(row)
            settled = " / ".join("-" if v is None else f"{100 * v:.1f}" for v in levels.values())
            print(
                f"{name:14s} shield={json.dumps(shield):28s} {best:6.2f} s  "
                f"success {100 * row['success_rate']:5.1f} %  ends {ends}  "
                f"settled per level {settled} % d",
                flush=True,
            )
    if args.out is not None:
        meta = {
            "policy": spec,
            "num_layouts": args.num_layouts,
            "layouts": args.layouts,
            "threads": torch.get_num_threads(),
            "torch": torch.__version__,
            "machine": platform.platform(),
            "processor": platform.processor() or platform.machine(),
        }
        args.out.write_text(json.dumps({"meta": meta, "rows": rows}, indent=1) + "\n")
    return 0


if __name__ == "__main__":
    sys.exit(main())
