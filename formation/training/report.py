"""The training run's report: curves, the evaluation table, trajectory plots and animations.

Everything is written under the run folder; ``report.md`` links it together.
"""

from __future__ import annotations

import json
import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import torch  # noqa: E402

from formation.config import EnvConfig  # noqa: E402
from formation.evaluation.harness import evaluate  # noqa: E402
from formation.evaluation.render import animate, plot_trajectories  # noqa: E402
from formation.evaluation.robustness import (  # noqa: E402
    formation_markdown,
    robustness_markdown,
    robustness_rows,
)
from formation.evaluation.rollout import record_episode  # noqa: E402
from formation.evaluation.tables import to_markdown  # noqa: E402
from formation.models import load_checkpoint  # noqa: E402
from formation.sim.rewards import FOLLOWER_TERMS, LEADER_TERMS  # noqa: E402

__all__ = [
    "write_report",
    "classical_rows",
    "robustness_section",
    "averaged_policy_sentence",
    "plot_learning_curves",
    "plot_success_curve",
    "first_reaching",
]


def _series(history: Sequence[Mapping], key: str) -> tuple[list[float], list[float]]:
    xs, ys = [], []
    for row in history:
        value = row.get(key)
        if value is not None and not (isinstance(value, float) and math.isnan(value)):
            xs.append(row["frames"])
            ys.append(value)
    return xs, ys


def _smooth(ys: list[float], window: int = 10) -> list[float]:
    out, acc = [], []
    for y in ys:
        acc.append(y)
        if len(acc) > window:
            acc.pop(0)
        out.append(sum(acc) / len(acc))
    return out


def plot_learning_curves(history: Sequence[Mapping], path: str | Path) -> Path:
    """Per-group returns, per-group reward terms, success rate and losses against frames."""
    keys = sorted({k for row in history for k in row})
    fig, axes = plt.subplots(2, 3, figsize=(15, 8))
    leader_terms, follower_terms = LEADER_TERMS, FOLLOWER_TERMS

    def terms(group: str, names: Sequence[str]) -> list[str]:
        return [k for k in keys if k.startswith(f"train/{group}/") and k.split("/")[-1] in names]

    panels = [
        ("episode return (training, with noise)", [k for k in keys if k.endswith("/return")]),
        ("leader reward terms (per step)", terms("leader", leader_terms)),
        ("follower reward terms (per step)", terms("followers", follower_terms)),
        ("success rate", ["train/success", "eval/success"]),
        ("critic loss", [k for k in keys if k.startswith("loss/") and k.endswith("/value")]),
        ("actor loss", [k for k in keys if k.startswith("loss/") and k.endswith("/actor")]),
    ]
    for ax, (title, names) in zip(axes.flat, panels, strict=True):
        for name in names:
            xs, ys = _series(history, name)
            if not xs:
                continue
            smooth = name != "eval/success"
            ax.plot(xs, _smooth(ys) if smooth else ys, label=name, marker=None if smooth else "o")
        ax.set_title(title)
        ax.set_xlabel("frames (env steps)")
        ax.grid(alpha=0.3)
        if ax.lines:
            ax.legend(fontsize=7)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def first_reaching(evals: Sequence[Mapping], level: float) -> Mapping | None:
    """The first periodic evaluation whose success rate reached ``level``, if any."""
    return next((e for e in evals if e["success"] >= level), None)


def plot_success_curve(evals: Sequence[Mapping], path: str | Path, level: float = 0.9) -> Path:
    """Deterministic-policy success on the training formation against frames and wall clock."""
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))
    frames = [e["frames"] for e in evals]
    times = [e["time_s"] for e in evals]
    success = [e["success"] for e in evals]
    for ax, xs, label in ((a, frames, "frames (env steps)"), (b, times, "wall clock (s)")):
        ax.plot(xs, success, marker="o")
        ax.axhline(level, color="grey", ls="--", lw=1)
        ax.set_xlabel(label)
        ax.set_ylabel("success rate")
        ax.set_ylim(-0.02, 1.02)
        ax.grid(alpha=0.3)
    hit = first_reaching(evals, level)
    title = (
        f"{level:.0%} reached after {hit['frames']} frames, {hit['time_s']:.0f} s"
        if hit
        else f"{level:.0%} not reached"
    )
    fig.suptitle(title)
    fig.tight_layout()
    path = Path(path)
    fig.savefig(path, dpi=100)
    plt.close(fig)
    return path


def averaged_policy_sentence(snapshot_frames: Sequence[int]) -> str | None:
    """The report's sentence on which weights a checkpoint deploys.

    Args:
        snapshot_frames: frame counts of the checkpoint's ``snapshots`` (``eval.average_fraction``),
            oldest first.

    Returns:
        None without snapshots (the checkpoint deploys its current weights).
    """
    if len(snapshot_frames) > 1:
        return (
            f"Its policy is the mean of the actor weights of {len(snapshot_frames)} snapshots "
            f"({snapshot_frames[0]} to {snapshot_frames[-1]} frames; `eval.average_fraction`, "
            "`eval.snapshot_interval_frames`)."
        )
    if snapshot_frames:
        return (
            f"Its policy is the actor weights of the snapshot at {snapshot_frames[0]} frames, "
            "the only one in the averaging window (`eval.average_fraction`, a share of "
            "`collector.total_frames`)."
        )
    return None


def classical_rows(
    formations: Sequence[str],
    num_layouts: int,
    env_config: Mapping | None,
    *,
    shield: Mapping | None = None,
    device: str = "cpu",
) -> list[dict]:
    """The classical controller's results on each of ``formations`` (in that order) over
    ``num_layouts`` bank layouts, in the physics ``env_config`` (``EnvConfig.to_dict()`` of the
    training physics, a trained checkpoint's ``"env_config"``; ``None``: the default
    ``EnvConfig``) with the leader's full steering range
    (:meth:`~formation.config.EnvConfig.full_leader_steering`); with ``shield`` (checked
    :class:`~formation.control.shield.SafetyShield` options), each formation's row is followed
    by the same controller's behind the safety shield. They do not depend on any training, so
    the recipe computes them first. The global torch RNG is left as it was."""
    config = None if env_config is None else EnvConfig.from_dict(env_config).full_leader_steering()
    with torch.random.fork_rng(devices=[]):
        return _bank_rows("classical", "classical", config, formations, num_layouts, shield, device)


def _bank_rows(
    policy,
    label: str,
    config,
    formations: Sequence[str],
    num_layouts: int,
    shield: Mapping | None,
    device: str,
) -> list[dict]:
    """``policy`` (an :func:`~formation.evaluation.harness.evaluate` spec) on each of
    ``formations`` over ``num_layouts`` bank layouts, labelled ``label``, each followed by
    ``policy`` behind the safety shield when ``shield`` holds its options."""
    variants = [(None, label)] + ([(dict(shield), f"{label} + shield")] if shield else [])
    return [
        evaluate(
            policy,
            name,
            config=config,
            num_layouts=num_layouts,
            device=device,
            formation_name=name,
            policy_name=variant_label,
            shield=options,
        )
        for name in formations
        for options, variant_label in variants
    ]


def write_report(
    out: str | Path,
    checkpoint: str | Path,
    history: Sequence[Mapping],
    evals: Sequence[Mapping],
    *,
    formations: Sequence[str],
    num_layouts: int,
    render: bool = True,
    shield: Mapping | None = None,
    classical: Sequence[Mapping] = (),
    suites: Sequence[str] = (),
    device: str = "cpu",
) -> Path:
    """Evaluates the checkpoint (and the classical controller) and writes ``out/report.md``.

    Args:
        out: the run folder.
        checkpoint: the trained checkpoint.
        history: one mapping per training iteration (``frames`` and logged scalars).
        evals: the periodic evaluations ``{"frames", "time_s", "success"}``.
        formations: the evaluated formations (preset names or formation files).
        num_layouts: evaluation bank layouts per formation.
        render: also a trajectory plot and an animation per formation (bank layout 0).
        shield: checked :class:`~formation.control.shield.SafetyShield` options: each policy's
            row is followed by the same policy's behind the shield; None: no shield rows.
        classical: the classical controller's rows to set beside the DDPG rows,
            :func:`classical_rows` of the same formations, layouts, physics and shield (the
            recipe computes them before training, to measure the report's cost), or none.
        suites: robustness suites (:data:`~formation.evaluation.suites.SUITES`) to add:
            :func:`robustness_section`, with the classical controller when ``classical`` is
            given.
        device: the torch device.

    Returns:
        The path of ``report.md``.
    """
    out = Path(out)
    (out / "history.json").write_text(json.dumps(list(history)))
    (out / "evals.json").write_text(json.dumps(list(evals), indent=1))
    ckpt = load_checkpoint(checkpoint)
    env_config = ckpt.get("env_config")  # evaluate in the training physics
    lines = [
        "# Training report",
        "",
        f"Evaluated checkpoint: `{Path(checkpoint).name}`, taken after "
        f"{ckpt['counters']['frames']} frames ({ckpt['counters']['train_time_s']:.0f} s of "
        "training).",
        "",
    ]
    policy = averaged_policy_sentence([snap["frames"] for snap in ckpt.get("snapshots", [])])
    if policy:
        lines += [policy, ""]
    timing_file = out / "timing.json"
    if timing_file.exists():
        timing = json.loads(timing_file.read_text())
        lines += [
            f"Training: {timing['train_time_s']:.0f} s, {timing['frames_per_s']:.0f} collected "
            f"frames/s, {timing['updates_per_s']:.1f} gradient updates/s (all groups).",
            "",
        ]
        budget = timing.get("budget")
        if budget and budget["budget_s"]:
            lines += [
                f"Budget: {budget['budget_s']:.0f} s for the whole run, this report included "
                f"(`train.time_budget_s`): the classical rows, computed before training, took "
                f"{budget['report_reserve_measured_s']:.0f} s, and training stopped so as to "
                f"keep {budget['report_reserve_s']:.0f} s for the rest of the report (the "
                f"machine {budget['slowdown']:.2f} times as slow as at the start of training).",
                "",
            ]
    if history:
        plot_learning_curves(history, out / "learning_curves.png")
        lines += ["## Learning curves", "", "![learning curves](learning_curves.png)", ""]
    if evals:
        plot_success_curve(evals, out / "success_curve.png")
        hit = first_reaching(evals, 0.9)
        lines += [
            "## Success on the training formation during training",
            "",
            "Deterministic policy, validation layouts (disjoint from the evaluation bank).",
            "",
            (
                f"90% success first measured after {hit['frames']} frames and "
                f"{hit['time_s']:.0f} s of training."
                if hit
                else "90% success was not reached during training."
            ),
            "",
            "![success curve](success_curve.png)",
            "",
        ]

    per = 2 if shield else 1  # rows per formation and policy
    if classical and len(classical) != per * len(formations):
        raise ValueError(
            f"{len(classical)} classical rows for {len(formations)} formations ({per} each)"
        )
    ddpg = _bank_rows(str(checkpoint), "ddpg", env_config, formations, num_layouts, shield, device)
    results = []
    for i in range(len(formations)):
        results += ddpg[per * i : per * (i + 1)] + list(classical[per * i : per * (i + 1)])
    (out / "results.json").write_text(json.dumps(results, indent=1))
    table = to_markdown(results)
    (out / "results.md").write_text(table)
    lines += ["## Evaluation on the bank (deterministic policy)", "", table, ""]
    if shield:
        lines += [
            "Rows `+ shield`: the same policy behind the safety shield "
            "(`formation.control.shield.SafetyShield`, the recipe's `shield` section): a vehicle "
            f"keeps its action unless holding it {shield['horizon_steps']} steps (the leader: long "
            f"enough to turn {shield['leader_turn_angle']} rad) comes within "
            f"{shield['margin']} m of a contact with what it senses, and otherwise takes the "
            "nearest of the candidate actions that stays clear. The policy is unchanged; "
            "training never used the shield.",
            "",
        ]

    if suites:
        lines += robustness_section(
            out, str(checkpoint), env_config, suites, num_layouts, shield, bool(classical), device
        )
    if render:
        lines += ["## One episode per formation (bank layout 0)", ""]
        for name in formations:
            episode = record_episode(
                str(checkpoint), {"formation": name, "config": env_config}, layout=0
            )
            stem = name.replace("/", "_").replace(".", "_")
            plot_trajectories(episode, out / f"{stem}_trajectory.png", title=f"ddpg on {name}")
            animate(episode, out / f"{stem}.gif")
            lines += [
                f"### {name}",
                "",
                f"![{name}]({stem}_trajectory.png)",
                "",
                f"[animation]({stem}.gif)",
                "",
            ]
    report = out / "report.md"
    report.write_text("\n".join(lines))
    return report


def robustness_section(
    out: Path,
    checkpoint: str,
    env_config: Mapping | None,
    suites: Sequence[str],
    num_layouts: int,
    shield: Mapping | None,
    with_classical: bool,
    device: str,
) -> list[str]:
    """The report's robustness tables: the checkpoint on every suite of ``suites``, and with
    ``with_classical`` the classical controller in the same physics (its full leader steering,
    as in :func:`classical_rows`), alone and behind the shield when ``shield`` holds its
    options; writes ``out/robustness.json`` and returns the report's lines."""
    kwargs = {"num_layouts": num_layouts, "shield": shield or False, "device": device}
    rows = robustness_rows({"ddpg": checkpoint}, suites, config=env_config, **kwargs)
    if with_classical:
        config = None if env_config is None else EnvConfig.from_dict(env_config)
        config = (config or EnvConfig()).full_leader_steering()
        with torch.random.fork_rng(devices=[]):
            rows += robustness_rows({"classical": "classical"}, suites, config=config, **kwargs)
    (out / "robustness.json").write_text(json.dumps(rows, indent=1))
    return [
        "## Robustness suites (deterministic policy)",
        "",
        f"Suites {', '.join(suites)} (`formation.evaluation.suites`), {num_layouts} layouts per "
        "formation; per suite, the mean over its formations:",
        "",
        robustness_markdown(rows),
        "Per formation: success (%), then the settled slot error (% of d):",
        "",
        formation_markdown(rows),
    ]
