"""Robustness suites: named, fixed evaluations beside the bank (docs/evaluation.md, *Robustness
suites*).

A suite is a list of :class:`SuiteEntry` ``(label, formation, env)``: a formation and the
:class:`~formation.config.EnvConfig` changes it is evaluated with. :func:`run_suite` runs
:func:`~formation.evaluation.harness.evaluate` on each entry, on the first ``num_layouts``
layouts of the evaluation bank *of the changed config*: :func:`~formation.sim.layouts.
evaluation_bank` draws layout ``i`` from the seed ``2 i + 1`` with that config's obstacle
parameters, so a suite's layouts are as fixed and seeded as the bank's, the same for every
policy. (They are other layouts than the bank's: another disc count draws another stream.)

The suites (:data:`SUITES`):

- ``bank``: ``paper-3``, ``paper-5``, ``paper-9``, ``recursive-27`` on the bank, the reference.
- ``dense``: the same four with 12 discs in every layout (training draws 4 to 8), once with
  the radii unchanged (8 to 20 m) and once bigger (12 to 30 m).
- ``chains``: every vehicle follows the previous one (:meth:`~formation.tree.Formation.chain`,
  20 m): 5 and 9 vehicles in single file (180 degrees), in a left and a right echelon (+-135
  degrees, the paper's Left and Right), and 15 in single file.
- ``lines``: lines abreast (:meth:`~formation.tree.Formation.line`): 5 and 9 vehicles 20 m
  apart, 9 vehicles 30 m apart, 15 vehicles 20 m apart (280 m wide), and the one-sided chain of
  5 at 90 degrees.
- ``random-trees``: :meth:`~formation.tree.Formation.random` trees (distances 15 to 40 m,
  bearings beside or behind the parent, slots >= 10 m apart, any depth) of 3, 6, ..., 30
  vehicles, from the seeds 0 to 9.
- ``failures``: ``paper-5``, ``paper-9`` and ``recursive-27`` on the bank's layouts with one
  and with two followers failing in every episode (``disturbances.failures``: each stops
  between 20 and 45 s and stays; its followers re-parent to their nearest surviving ancestor).
- ``noise``: the four bank formations on the bank's layouts with noisy sensing (every sensed
  position off by 0.5 m and heading by 0.05 rad, standard deviations).
- ``delay``: the same with every action applied one step (0.5 s) late.

A formation that cannot run in its config (it does not fit the map, or its vehicles would start
in contact) is not evaluated: its row says so under ``"refused"`` (:func:`refusal`), and
:func:`suite_markdown` and the command line print the reason.
"""

from __future__ import annotations

import math
from collections.abc import Callable, Mapping, Sequence
from dataclasses import dataclass, field
from typing import Any

from formation.config import EnvConfig
from formation.control.shield import shield_refusal
from formation.evaluation.harness import evaluate
from formation.evaluation.policies import policy_label, spec_env_config
from formation.evaluation.tables import to_markdown
from formation.sim.formations import closest_gap, start_positions
from formation.tree import LEFT, RIGHT, Formation, FormationError

__all__ = ["SuiteEntry", "SUITES", "suite", "refusal", "run_suite", "suite_markdown"]

PRESET_NAMES = ("paper-3", "paper-5", "paper-9", "recursive-27")
DENSE = {"obstacles.min_obstacles": 12, "obstacles.max_obstacles": 12}
"""Every layout with 12 discs, radii as in training (8 to 20 m)."""
DENSE_BIG = DENSE | {"obstacles.min_obstacle_radius": 12.0, "obstacles.max_obstacle_radius": 30.0}
"""Every layout with 12 discs of 12 to 30 m."""
NOISE = {"disturbances.position_noise": 0.5, "disturbances.heading_noise": 0.05}
"""Gaussian errors on what every vehicle senses: 0.5 m per axis, 0.05 rad."""
DELAY = {"disturbances.actuation_delay": 1}
"""Every action applied one step late."""
RANDOM_SIZES = (3, 6, 9, 12, 15, 18, 21, 24, 27, 30)
"""The sizes of the ``random-trees`` suite; tree ``i`` comes from the seed ``i``."""


@dataclass(frozen=True)
class SuiteEntry:
    """One evaluation of a suite.

    Attributes:
        label: the table's formation label.
        formation: the formation evaluated.
        env: changes of the evaluation's :class:`~formation.config.EnvConfig`, as for
            :meth:`~formation.config.EnvConfig.replace` (``{"obstacles.max_obstacles": 12}``),
            on top of the policy's config.
    """

    label: str
    formation: Formation
    env: Mapping[str, Any] = field(default_factory=dict)


def _bank() -> list[SuiteEntry]:
    return [SuiteEntry(name, Formation.preset(name)) for name in PRESET_NAMES]


def _dense() -> list[SuiteEntry]:
    return [
        SuiteEntry(f"{name} {label}", Formation.preset(name), env)
        for env, label in ((DENSE, "12 discs"), (DENSE_BIG, "12 big discs"))
        for name in PRESET_NAMES
    ]


def _chains() -> list[SuiteEntry]:
    bearings = {180: math.pi, 135: LEFT, -135: RIGHT}  # degrees: rad
    shapes = [(n, b) for n in (5, 9) for b in bearings] + [(15, 180)]
    return [SuiteEntry(f"chain-{n} {b}°", Formation.chain(n, 20.0, bearings[b])) for n, b in shapes]


def _lines() -> list[SuiteEntry]:
    lines = [(5, 20.0), (9, 20.0), (9, 30.0), (15, 20.0)]
    return [SuiteEntry(f"line-{n} {s:g} m", Formation.line(n, s)) for n, s in lines] + [
        SuiteEntry("chain-5 90°", Formation.chain(5, 20.0, math.pi / 2))
    ]


def _random_trees() -> list[SuiteEntry]:
    return [
        SuiteEntry(f"random-{n} s{seed}", Formation.random(n, seed=seed))
        for seed, n in enumerate(RANDOM_SIZES)
    ]


def _failures() -> list[SuiteEntry]:
    return [
        SuiteEntry(f"{name} {k} failed", Formation.preset(name), {"disturbances.failures": k})
        for k in (1, 2)
        for name in PRESET_NAMES[1:]
    ]


def _noise() -> list[SuiteEntry]:
    return [SuiteEntry(f"{n} noisy sensing", Formation.preset(n), NOISE) for n in PRESET_NAMES]


def _delay() -> list[SuiteEntry]:
    return [SuiteEntry(f"{n} 1-step delay", Formation.preset(n), DELAY) for n in PRESET_NAMES]


SUITES: dict[str, Callable[[], list[SuiteEntry]]] = {
    "bank": _bank,
    "dense": _dense,
    "chains": _chains,
    "lines": _lines,
    "random-trees": _random_trees,
    "failures": _failures,
    "noise": _noise,
    "delay": _delay,
}
"""The named suites (module docstring), each a function building its entries."""


def suite(name: str) -> list[SuiteEntry]:
    """The entries of the suite ``name`` (:data:`SUITES`).

    Example:
        >>> [e.label for e in suite("dense")][:2]
        ['paper-3 12 discs', 'paper-5 12 discs']
    """
    if name not in SUITES:
        raise ValueError(f"unknown suite {name!r}; suites: {', '.join(SUITES)}")
    return SUITES[name]()


def refusal(formation: Formation, config: EnvConfig) -> str | None:
    """Why ``formation`` cannot run in ``config``, or ``None`` if it can: it does not fit the
    map (the env's own check, :func:`~formation.sim.formations.start_positions`: the message
    gives the span), or two of its vehicles would start in contact (starts closer than two
    vehicle radii).

    Example:
        >>> refusal(Formation.chain(30), EnvConfig())[:31]
        'the formation spans 580.0 m, mo'
        >>> refusal(Formation.chain(9), EnvConfig()) is None
        True
    """
    config = config.evaluation()
    try:
        starts = start_positions(formation, config)
    except FormationError as err:
        return str(err)
    gap = float(closest_gap(starts.unsqueeze(0))[0])
    contact = 2 * config.vehicles.vehicle_radius
    if gap < contact:
        return (
            f"two vehicles start {gap:.2f} m apart, in contact (vehicles touch below "
            f"{contact:g} m): raise the formation's min_separation ({formation.min_separation} "
            f"m) or world.start_scale ({config.world.start_scale:.3f})"
        )
    return None


def run_suite(
    policy,
    name: str | Sequence[SuiteEntry],
    *,
    num_layouts: int | None = None,
    config: EnvConfig | Mapping | None = None,
    shield: bool | Mapping | None = None,
    **evaluate_kwargs,
) -> list[dict]:
    """Evaluates ``policy`` on every entry of a suite.

    Args:
        policy: as for :func:`~formation.evaluation.harness.evaluate`.
        name: a suite's name (:data:`SUITES`) or a list of entries of your own.
        num_layouts: layouts per entry (default the whole bank, ``eval_bank_size``).
        config: the base config (default: a checkpoint's own, else the task's); each entry's
            ``env`` changes go on top.
        shield: as for :func:`~formation.evaluation.harness.evaluate`.
        **evaluate_kwargs: passed on to :func:`~formation.evaluation.harness.evaluate`
            (``bank_offset``, ``device``, ``settle_time``, ``leader_policy``, ...).

    Returns:
        One row per entry, in order: :func:`~formation.evaluation.harness.evaluate`'s result
        with ``"suite"`` and ``"env"`` (the entry's changes) added, or for a formation that
        cannot run (:func:`refusal`) ``{"suite", "formation", "policy", "num_vehicles", "env",
        "refused"}``, ``"refused"`` the reason.
    """
    entries = suite(name) if isinstance(name, str) else list(name)
    label = name if isinstance(name, str) else "custom"
    if config is None:
        config = spec_env_config(policy) or EnvConfig()
    elif isinstance(config, Mapping):
        config = EnvConfig.from_dict(config)
    rows = []
    for entry in entries:
        changed = config.replace(**entry.env)
        why = refusal(entry.formation, changed)
        if why is None and shield:
            why = shield_refusal(changed)
        if why is not None:
            shielded = " + shield" if shield else ""
            rows.append(
                {
                    "suite": label,
                    "formation": entry.label,
                    "policy": evaluate_kwargs.get("policy_name") or policy_label(policy) + shielded,
                    "num_vehicles": entry.formation.num_vehicles,
                    "env": dict(entry.env),
                    "refused": why,
                }
            )
            continue
        row = evaluate(
            policy,
            entry.formation,
            config=changed,
            num_layouts=num_layouts,
            shield=shield,
            formation_name=entry.label,
            **evaluate_kwargs,
        )
        rows.append({"suite": label, "env": dict(entry.env), **row})
    return rows


def suite_markdown(rows: Sequence[Mapping]) -> str:
    """The :func:`~formation.evaluation.tables.to_markdown` table of the rows that ran, then one
    line per refused formation with its reason."""
    ran = [r for r in rows if "refused" not in r]
    text = to_markdown(ran) if ran else ""
    refused = [r for r in rows if "refused" in r]
    if refused:
        text += "\n" if text else ""
        text += "".join(
            f"- refused: {r['formation']} ({r['num_vehicles']} vehicles): {r['refused']}\n"
            for r in refused
        )
    return text
