"""A comparison table of evaluation results (:func:`to_markdown`)."""

from __future__ import annotations

from collections.abc import Mapping, Sequence

__all__ = ["to_markdown"]


def _pct(x: float | None, digits: int = 1) -> str:
    return "–" if x is None else f"{100 * x:.{digits}f} %"


def _num(x: float | None, digits: int = 1, unit: str = "") -> str:
    return "–" if x is None else f"{x:.{digits}f}{unit}"


def to_markdown(results: Sequence[Mapping]) -> str:
    """A comparison table of :func:`~formation.evaluation.harness.evaluate` results, one row
    per (policy, formation).

    Columns: success rate; each end kind (obstacle, route, vehicle, out of map, time limit);
    slot error mean / max / after settling as % of the slot distance (after settling also in m);
    the after-settling error per tree level (% of d); time to target (s); leader path ratio;
    returns per group. Where a row has failures (``disturbances.failures``), a "hit failed"
    column after "vehicle": the share of episodes in which a vehicle touched a failed one.
    """
    faults = any("failures" in r for r in results)
    header = [
        "policy",
        "formation",
        "layouts",
        "success",
        "obstacle",
        "route",
        "vehicle",
        *(["hit failed"] if faults else []),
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
                *([_pct(r.get("failures", {}).get("hit_failed_rate"), 0)] if faults else []),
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
