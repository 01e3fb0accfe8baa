"""``python -m formation.evaluate``: evaluate policies on the bank from the command line.

Examples::

    python -m formation.evaluate --policy classical --formation paper-9
    python -m formation.evaluate --checkpoint outputs/run/checkpoint.pt --formation recursive-27 \\
        --shield
    python -m formation.evaluate --checkpoint outputs/run/checkpoint.pt \\
        --formation paper-3 paper-9 --out results.json --markdown results.md \\
        --render plots/ --layout 3
    python -m formation.evaluate --policy classical --env obstacles.min_obstacles=0 \\
        --env obstacles.max_obstacles=0 --max-steps 200
    python -m formation.evaluate --policy classical --suite dense --num-layouts 50 --shield

It prints the :func:`~formation.evaluation.tables.to_markdown` table of one
:func:`~formation.evaluation.harness.evaluate` per formation, in the checkpoint's own physics
(its stored env config, training-only randomisation off) with the ``--env`` changes on top;
with ``--suite`` one per entry of that robustness suite
(:func:`~formation.evaluation.suites.run_suite`), each entry's changes on top of those.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
from collections.abc import Sequence
from pathlib import Path

import torch
import yaml

from formation.checkpoint import CheckpointError
from formation.config import GROUPS, REMOVED_OPTIONS, EnvConfig
from formation.control.shield import check_shield_options
from formation.evaluation.harness import evaluate
from formation.evaluation.policies import policy_label, spec_env_config
from formation.evaluation.rollout import record_episode
from formation.evaluation.suites import SUITES, run_suite, suite_markdown
from formation.evaluation.tables import to_markdown
from formation.sim.events import Event
from formation.tree import PRESETS, FormationError, as_formation

__all__ = ["parse_env_overrides", "main"]

_GROUP_OF = {f.name: g for g, cls in GROUPS.items() for f in dataclasses.fields(cls)}


def parse_env_overrides(items: Sequence[str]) -> dict:
    """``["GROUP.KEY=VALUE", ...]`` as a mapping of :class:`~formation.config.EnvConfig`
    changes for :meth:`~formation.config.EnvConfig.replace` (``{"world.max_steps": 200}``),
    each VALUE read as YAML (``0``, ``2.5``, ``true``, ``[0, 100]``). ``GROUP=MAPPING``
    (``world={max_steps: 200, dt: 0.25}``) sets several keys of a group.

    Raises:
        ValueError: naming an item without ``=``, with an empty key, a key without its group
            (and which group it is in), a key given twice or a VALUE that is not YAML. The
            keys and the types themselves are checked by
            :meth:`~formation.config.EnvConfig.replace`.
    """
    out: dict = {}
    for item in items:
        key, sep, text = item.partition("=")
        key = key.strip()
        if not sep or not key:
            raise ValueError(f"{item!r} is not GROUP.KEY=VALUE")
        if key in _GROUP_OF:
            raise ValueError(
                f"{item!r}: give the key with its group, {_GROUP_OF[key]}.{key}={text}"
            )
        if "." not in key and key not in GROUPS and key not in REMOVED_OPTIONS:
            raise ValueError(
                f"{item!r}: {key!r} is no EnvConfig key; give GROUP.KEY=VALUE, groups: "
                f"{', '.join(GROUPS)}"
            )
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
        description="Evaluate a policy on the fixed obstacle bank (one episode per layout).",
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
        help="run the policy behind the safety shield (formation.control.shield.SafetyShield)",
    )
    shield = check_shield_options()  # the defaults
    for name, kind, unit in (
        ("horizon_steps", int, "with --shield; "),
        ("leader_turn_angle", float, "rad; "),
        ("margin", float, "m; "),
        ("turn_candidates", int, ""),
    ):
        flag = "--shield-" + name.replace("_", "-")
        p.add_argument(flag, type=kind, help=f"({unit}default {shield[name]:g})")
    p.add_argument(
        "--formation",
        nargs="+",
        help=f"preset(s) ({', '.join(sorted(PRESETS))}) or YAML/JSON formation file(s) "
        "(default paper-3)",
    )
    p.add_argument(
        "--suite",
        choices=list(SUITES),
        help="a robustness suite (formation.evaluation.suites) instead of --formation: its "
        "formations, each with its env changes on top of --env",
    )
    p.add_argument("--num-layouts", type=int, default=None, help="default: the whole bank")
    p.add_argument("--bank-offset", type=int, default=0)
    p.add_argument("--settle-time", type=float, default=20.0, help="s")
    p.add_argument(
        "--max-steps", type=int, default=None, help="the episode limit (--env world.max_steps)"
    )
    p.add_argument(
        "--env",
        action="append",
        default=[],
        metavar="GROUP.KEY=VALUE",
        help="an EnvConfig field of the evaluation env, on top of the checkpoint's (VALUE is "
        "read as YAML); repeatable, e.g. --env obstacles.min_obstacles=0 --env "
        "obstacles.max_obstacles=0 for layouts without discs. The training-only "
        "randomisation stays off",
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


def _shield(args, parser: argparse.ArgumentParser) -> dict | None:
    """The checked safety shield options of ``--shield`` and ``--shield-*``, or ``None``."""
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
    if not args.shield:
        return None
    try:
        return check_shield_options(**options)
    except ValueError as err:
        parser.error(f"--shield: {err}")


def _formations(args, parser: argparse.ArgumentParser) -> list[tuple[str, object]]:
    """``(table label, Formation)`` of every ``--formation``."""
    formations = []
    for name in args.formation or ["paper-3"]:
        try:
            tree = as_formation(name)
        except FormationError as err:
            parser.error(f"--formation {name}: {err}")
        except FileNotFoundError:
            parser.error(f"--formation {name}: no such file")
        formations.append((name if name in PRESETS else Path(name).stem, tree))
    return formations


def _env_config(args, parser: argparse.ArgumentParser, spec) -> EnvConfig:
    """The checkpoint's env config (the task's defaults for ``--policy``) with ``--env`` and
    ``--max-steps`` on top."""
    try:
        config = spec_env_config(spec) or EnvConfig()
    except CheckpointError as err:
        parser.error(str(err))
    try:
        overrides = parse_env_overrides(args.env)
    except ValueError as err:
        parser.error(f"--env: {err}")
    if args.max_steps is not None:
        if "world.max_steps" in overrides or "max_steps" in overrides.get("world", {}):
            parser.error("--max-steps and --env world.max_steps=... both given")
        overrides["world.max_steps"] = args.max_steps
    try:
        return config.replace(**overrides)
    except (TypeError, ValueError) as err:
        parser.error(f"--env: {err}")


def _write(results: list[dict], table: str, args) -> None:
    for path, text in ((args.out, json.dumps(results, indent=2) + "\n"), (args.markdown, table)):
        if path is not None:
            path.parent.mkdir(parents=True, exist_ok=True)
            path.write_text(text)


def _render(spec, formations, config: EnvConfig, shield: dict | None, args) -> None:
    """A PNG and a GIF of bank layout ``--layout`` per formation, under ``--render``."""
    # matplotlib is heavy to import: only when drawing
    from formation.evaluation.render import animate, plot_trajectories

    args.render.mkdir(parents=True, exist_ok=True)
    label = policy_label(spec) + ("_shield" if shield else "")
    for name, tree in formations:
        env = {"formation": tree, "config": config, "device": args.device}
        episode = record_episode(spec, env, args.layout, shield=shield)
        stem = args.render / f"{label}_{name}_layout{args.layout}"
        plot_trajectories(episode, stem.with_suffix(".png"))
        animate(episode, stem.with_suffix(".gif"), fps=args.fps, stride=args.stride)
        print(f"wrote {stem}.png and {stem}.gif ({Event(episode['event']).name.lower()})")


def _evaluation_options(args, config: EnvConfig, shield: dict | None) -> dict:
    """The options of :func:`~formation.evaluation.harness.evaluate` the flags set, for a
    formation and for every entry of a suite alike."""
    return {
        "config": config,
        "num_layouts": args.num_layouts,
        "bank_offset": args.bank_offset,
        "device": args.device,
        "settle_time": args.settle_time,
        "return_episodes": args.episodes,
        "leader_policy": args.leader_policy,
        "shield": shield,
    }


def _run_suite(spec, config: EnvConfig, shield: dict | None, args) -> int:
    """``--suite``: the table of every entry, and on stderr the formations refused (status 1
    when there are any)."""
    try:
        rows = run_suite(spec, args.suite, **_evaluation_options(args, config, shield))
    except (ValueError, RuntimeError, KeyError) as err:
        print(f"error: evaluating {spec} on suite {args.suite}: {err}", file=sys.stderr)
        return 1
    table = suite_markdown(rows)
    print(table, end="")
    _write(rows, table, args)
    refused = [r for r in rows if "refused" in r]
    for r in refused:
        print(
            f"error: suite {args.suite}: {r['formation']} refused: {r['refused']}", file=sys.stderr
        )
    return 1 if refused else 0


def main(argv: Sequence[str] | None = None) -> int:
    """Runs the command line; returns the exit status (argument errors exit with 2)."""
    parser = _parser()
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    spec = args.checkpoint if args.checkpoint is not None else args.policy
    if args.num_layouts is not None and args.num_layouts < 1:
        parser.error("--num-layouts must be >= 1")
    if args.leader_policy is not None and args.render is not None:
        parser.error("--render draws the policy alone: leave out --leader-policy")
    shield = _shield(args, parser)
    if args.suite is not None:
        if args.formation is not None or args.render is not None:
            parser.error("--suite evaluates its own formations: leave out --formation, --render")
        return _run_suite(spec, _env_config(args, parser, spec), shield, args)
    formations = _formations(args, parser)
    config = _env_config(args, parser, spec)
    results, options = [], _evaluation_options(args, config, shield)
    for name, tree in formations:
        try:
            result = evaluate(spec, tree, formation_name=name, **options)
        except (ValueError, RuntimeError, KeyError) as err:
            print(f"error: evaluating {spec} on {name}: {err}", file=sys.stderr)
            return 1
        results.append(result)
    table = to_markdown(results)
    print(table, end="")
    _write(results, table, args)
    if args.render is not None:
        _render(spec, formations, config, shield, args)
    return 0
