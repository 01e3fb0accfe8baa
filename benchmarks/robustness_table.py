"""The robustness table of trained policies beside the classical controller.

    python benchmarks/robustness_table.py RUN/checkpoint.pt [RUN2/checkpoint.pt ...] \
        --suites bank dense random-trees failures --num-layouts 100 --out outputs/robustness
    python benchmarks/robustness_table.py RUN/checkpoint.pt --env obstacles.max_obstacles=8

Every checkpoint given is one seed of one recipe: the DDPG rows are their mean (min–max of the
success beside it). Each checkpoint runs in the physics it was trained in; with ``--env`` every
policy runs in the first checkpoint's physics with those changes (a run trained with other
layouts, evaluated on the task's). Writes ``<out>/robustness.json`` and
``<out>/robustness.md`` (the table per suite, then per formation:
formation.evaluation.robustness) and prints the tables.
"""

from __future__ import annotations

import argparse
import json
import time
from pathlib import Path

import torch

from formation.config import EnvConfig
from formation.evaluation.cli import parse_env_overrides
from formation.evaluation.robustness import (
    ROBUSTNESS_SUITES,
    formation_markdown,
    robustness_markdown,
    robustness_rows,
)
from formation.models import load_checkpoint


def main(argv: list[str] | None = None) -> None:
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
    parser.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="GROUP.KEY=VALUE",
        help="an EnvConfig field on top of the first checkpoint's physics, for every policy "
        "(as for python -m formation.evaluate; repeatable)",
    )
    parser.add_argument("--out", type=Path, default=Path("outputs/robustness"))
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    checkpoints = [str(p) for p in args.checkpoints]
    physics = EnvConfig.from_dict(load_checkpoint(checkpoints[0])["env_config"])
    # ValueError/TypeError name a bad item; they stop the script before any evaluation
    physics = physics.replace(**parse_env_overrides(args.env))
    policies: dict[str, object] = {}
    if not args.classical_only:
        policies[f"ddpg ({len(checkpoints)} seeds)"] = checkpoints
    if not args.no_classical:
        policies["classical"] = "classical"
    started = time.perf_counter()
    rows = []
    for label, spec in policies.items():
        # without --env each checkpoint runs in its own physics; the classical controller in
        # the first's, with the full leader steering it is compared in
        # (formation.config.EnvConfig.full_leader_steering)
        kwargs = {"config": physics} if args.env else {}
        if spec == "classical":
            kwargs["config"] = physics.full_leader_steering()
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
