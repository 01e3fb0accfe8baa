"""Training speed of the DDPG recipe: collected frames/s and gradient updates/s.

    python benchmarks/training_throughput.py                    # 64,000 frames, paper-3
    python benchmarks/training_throughput.py --frames 128000 --formation paper-9 --threads 1
    python benchmarks/training_throughput.py network.num_cells=256   # any recipe override

Runs ``recipes/ddpg_formation.py`` with its defaults except a shorter run, no evaluation, no
report and no logger, and prints the run's ``timing.json``: training wall clock (collection and
updates; the first ``init_random_frames`` frames are collected without updates), collected
frames per second and gradient updates per second (both groups, one update = one actor step and
one critic step). For the time and frames the default run needs to reach 90 % success, see the
``success_curve.png`` of its report.
"""

from __future__ import annotations

import argparse
import json
import subprocess
import sys
import tempfile
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--frames", type=int, default=64_000)
    parser.add_argument("--formation", default="paper-3")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--device", default="cpu")
    parser.add_argument(
        "overrides", nargs="*", help="further recipe overrides, e.g. network.num_cells=256"
    )
    args = parser.parse_args(argv)
    with tempfile.TemporaryDirectory() as tmp:
        cmd = [
            sys.executable,
            str(ROOT / "recipes" / "ddpg_formation.py"),
            f"output_dir={tmp}",
            f"collector.total_frames={args.frames}",
            f"env.formation={args.formation}",
            f"threads={args.threads}",
            f"device={args.device}",
            "eval.interval_frames=0",
            "eval.formations=[]",
            "eval.render=false",
            "checkpoint.interval_frames=0",
            "logger.backend=none",
            "logger.progress_bar=false",
            "train.time_budget_s=0",
            *args.overrides,
        ]
        subprocess.run(cmd, check=True, cwd=ROOT, stdout=subprocess.DEVNULL)
        timing = json.loads((Path(tmp) / "timing.json").read_text())
    timing.update(
        frames=args.frames, formation=args.formation, threads=args.threads, overrides=args.overrides
    )
    print(json.dumps(timing, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
