"""The robustness table: policies on the robustness suites, one row per (suite, policy), the
suite's formations averaged (docs/evaluation.md, *The robustness table*).

:func:`robustness_rows` runs :func:`~formation.evaluation.suites.run_suite` for every policy
(alone and, if asked, behind the safety shield) on every suite; :func:`summarise` reduces a
suite's results to its means; :func:`robustness_markdown` writes the table. Several trained
policies of one recipe (seeds) given under one label are averaged too, so a row is a mean over
seeds and formations, with the seeds' min–max beside the success.
"""

from __future__ import annotations

from collections.abc import Mapping, Sequence

from formation.evaluation.suites import run_suite

__all__ = [
    "robustness_rows",
    "summarise",
    "robustness_markdown",
    "formation_markdown",
    "ROBUSTNESS_SUITES",
]

ROBUSTNESS_SUITES = ("bank", "dense", "random-trees", "failures")
"""The suites of the table by default: the bank, clutter, other trees, failing vehicles."""


def _mean(values: Sequence[float | None]) -> float | None:
    kept = [v for v in values if v is not None]
    return sum(kept) / len(kept) if kept else None


def summarise(rows: Sequence[Mapping]) -> dict:
    """The means over one suite's evaluated rows (refused formations left out): ``success``,
    ``obstacle`` (obstacle and route contacts), ``vehicle``, ``out_of_map``, ``hit_failed``
    (``None`` without failures), ``settled`` (after-settling slot error, share of d) overall and
    per tree level (``levels``: ``{level: share}``), ``formations`` (evaluated), ``refused``."""
    ran = [r for r in rows if "refused" not in r]
    ends = [r["end_rates"] for r in ran]
    levels: dict[str, list] = {}
    for r in ran:
        for lv, s in r["formation_error"]["levels"].items():
            levels.setdefault(lv, []).append(s["settled_rel"])
    faults = [r["failures"]["hit_failed_rate"] for r in ran if "failures" in r]
    return {
        "formations": len(ran),
        "refused": len(rows) - len(ran),
        "success": _mean([r["success_rate"] for r in ran]),
        "obstacle": _mean([e["obstacle"] + e["route"] for e in ends]),
        "vehicle": _mean([e["vehicle"] for e in ends]),
        "out_of_map": _mean([e["out_of_map"] for e in ends]),
        "hit_failed": _mean(faults) if faults else None,
        "settled": _mean([r["formation_error"]["overall"]["settled_rel"] for r in ran]),
        "levels": {lv: _mean(v) for lv, v in sorted(levels.items(), key=lambda kv: int(kv[0]))},
    }


def robustness_rows(
    policies: Mapping[str, object | Sequence[object]],
    suites: Sequence[str] = ROBUSTNESS_SUITES,
    *,
    num_layouts: int | None = None,
    shield: bool | Mapping = True,
    **run_suite_kwargs,
) -> list[dict]:
    """Every policy on every suite.

    Args:
        policies: ``{label: spec}``, a spec as :func:`~formation.evaluation.harness.evaluate`
            takes it (``"classical"``, a checkpoint path, a module), or a list of specs (the
            seeds of one recipe), averaged into one row.
        suites: names of :data:`~formation.evaluation.suites.SUITES`.
        num_layouts: layouts per formation (default the whole bank).
        shield: also a ``"<label> + shield"`` row behind the safety shield (a mapping: its
            :class:`~formation.control.shield.SafetyShield` options).
        **run_suite_kwargs: passed to :func:`~formation.evaluation.suites.run_suite`.

    Returns:
        ``[{"suite", "policy", "seeds", "summary", "per_seed", "per_formation"}]``: ``summary``
        the mean of the seeds' :func:`summarise` values, ``per_seed`` each seed's,
        ``per_formation`` ``[{"formation", "summary", "per_seed"}]`` the same for each of the
        suite's formations alone.
    """
    out = []
    for name in suites:
        for label, specs in policies.items():
            specs = list(specs) if isinstance(specs, list | tuple) else [specs]
            for shielded in (False, True) if shield else (False,):
                options = (shield if isinstance(shield, Mapping) else True) if shielded else None
                runs = [
                    run_suite(
                        spec, name, num_layouts=num_layouts, shield=options, **run_suite_kwargs
                    )
                    for spec in specs
                ]
                per_seed = [summarise(rows) for rows in runs]
                per_formation = []
                for i, first in enumerate(runs[0]):
                    each = [summarise([rows[i]]) for rows in runs]
                    per_formation.append(
                        {
                            "formation": first["formation"],
                            "summary": _average(each),
                            "per_seed": each,
                        }
                    )
                out.append(
                    {
                        "suite": name,
                        "policy": label + (" + shield" if shielded else ""),
                        "seeds": len(specs),
                        "summary": _average(per_seed),
                        "per_seed": per_seed,
                        "per_formation": per_formation,
                    }
                )
    return out


def _average(summaries: Sequence[dict]) -> dict:
    first = summaries[0]
    out = {k: _mean([s[k] for s in summaries]) for k in first if k != "levels"}
    out["levels"] = {lv: _mean([s["levels"].get(lv) for s in summaries]) for lv in first["levels"]}
    return out


def _pct(x: float | None) -> str:
    return "–" if x is None else f"{100 * x:.0f}"


def robustness_markdown(rows: Sequence[Mapping]) -> str:
    """The table of :func:`robustness_rows`: per (suite, policy) the mean success (%; with
    several seeds their min–max), the ends by obstacle (and route), vehicle and map edge, the
    contacts with a failed vehicle, and the settled slot error overall and per tree level (% of
    d), every figure a mean over the suite's formations (and seeds)."""
    header = "| suite | policy | success (%) | obstacle | vehicle | off map | hit failed | "
    header += "settled (% d) | per level L1, L2, ... (% d) |"
    lines = [header, "|" + "---|" * 9]
    for r in rows:
        s = r["summary"]
        success = _success(s, r["per_seed"])
        levels = ", ".join(f"{100 * v:.1f}" if v is not None else "–" for v in s["levels"].values())
        settled = "–" if s["settled"] is None else f"{100 * s['settled']:.1f}"
        lines.append(
            f"| {r['suite']} ({s['formations']:.0f}) | {r['policy']} | {success} | "
            f"{_pct(s['obstacle'])} | {_pct(s['vehicle'])} | {_pct(s['out_of_map'])} | "
            f"{_pct(s['hit_failed'])} | {settled} | {levels} |"
        )
    return "\n".join(lines) + "\n"


def _success(summary: Mapping, per_seed: Sequence[Mapping]) -> str:
    if not summary["formations"]:
        return "refused"
    text = _pct(summary["success"])
    each = [p["success"] for p in per_seed if p["success"] is not None]
    if len(each) > 1:
        text += f" ({_pct(min(each))}–{_pct(max(each))})"
    return text


def formation_markdown(rows: Sequence[Mapping]) -> str:
    """One line per (suite, formation) of :func:`robustness_rows`, one column per policy: the
    success (%; with several seeds their min–max) and the settled slot error (% of d)."""
    policies = list(dict.fromkeys(r["policy"] for r in rows))
    cells: dict[tuple[str, str], dict[str, str]] = {}
    for r in rows:
        for f in r["per_formation"]:
            s = f["summary"]
            text = _success(s, f["per_seed"])
            if s["settled"] is not None:
                text += f" · {100 * s['settled']:.1f}"
            cells.setdefault((r["suite"], f["formation"]), {})[r["policy"]] = text
    lines = ["| suite | formation | " + " | ".join(policies) + " |"]
    lines.append("|" + "---|" * (2 + len(policies)))
    for (suite_name, formation), by_policy in cells.items():
        row = [by_policy.get(p, "") for p in policies]
        lines.append(f"| {suite_name} | {formation} | " + " | ".join(row) + " |")
    return "\n".join(lines) + "\n"
