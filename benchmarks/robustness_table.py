"""The robustness table of trained policies beside the classical controller.

    python benchmarks/robustness_table.py RUN/checkpoint.pt [RUN2/checkpoint.pt ...] \
        --suites bank dense random-trees failures --num-layouts 100 --out outputs/robustness

Every checkpoint given is one seed of one recipe: the DDPG rows are their mean (min–max of the
success beside it). Writes ``<out>/robustness.json`` and ``<out>/robustness.md`` (the table per
suite, then per formation: formation.evaluation.robustness) and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from formation.config import EnvConfig
from formation.evaluation.robustness import (
    ROBUSTNESS_SUITES,
    formation_markdown,
    robustness_markdown,
    robustness_rows,
)
from formation.models import load_checkpoint


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("checkpoints", nargs="+", type=Path)
    parser.add_argument("--suites", nargs="+", default=list(ROBUSTNESS_SUITES))
    parser.add_argument("--num-layouts", type=int, default=100)
    parser.add_argument("--no-classical", action="store_true")
    parser.add_argument(
        "--classical-only", action="store_true", help="the checkpoints give only the physics"
    )
    parser.add_argument("--no-shield", action="store_true")
    parser.add_argument("--threads", type=int, default=0)
    parser.add_argument("--out", type=Path, default=Path("outputs/robustness"))
    args = parser.parse_args()
    if args.threads:
        torch.set_num_threads(args.threads)
    checkpoints = [str(p) for p in args.checkpoints]
    policies: dict[str, object] = {}
    if not args.classical_only:
        policies[f"ddpg ({len(checkpoints)} seeds)"] = checkpoints
    if not args.no_classical:
        # the classical controller in the trained runs' physics, with the full leader steering
        # it is compared in (formation.config.EnvConfig.full_leader_steering)
        physics = load_checkpoint(checkpoints[0])["env_config"]
        policies["classical"] = "classical"
    started = time.perf_counter()
    rows = []
    for label, spec in policies.items():
        kwargs = {}
        if spec == "classical":
            kwargs["config"] = EnvConfig.from_dict(physics).full_leader_steering()
        rows += robustness_rows(
            {label: spec},
            args.suites,
            num_layouts=args.num_layouts,
            shield=not args.no_shield,
            **kwargs,
        )
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "robustness.json").write_text(json.dumps(rows, indent=1))
    table = robustness_markdown(rows) + "\n" + formation_markdown(rows)
    (args.out / "robustness.md").write_text(table)
    print(table)
    print(f"{time.perf_counter() - started:.0f} s")


if __name__ == "__main__":
    main()
