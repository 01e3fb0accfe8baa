"""The robustness table (formation.evaluation.robustness): means over a suite's formations and
over seeds, refused entries left out, and the markdown it writes."""

import pytest

from formation.evaluation.robustness import (
    formation_markdown,
    robustness_markdown,
    robustness_rows,
    summarise,
)


def _row(success, obstacle=0.0, vehicle=0.0, levels=None, hit=None):
    levels = levels or {"1": 0.1}
    row = {
        "success_rate": success,
        "end_rates": {"obstacle": obstacle, "route": 0.0, "vehicle": vehicle, "out_of_map": 0.0},
        "formation_error": {
            "overall": {"settled_rel": sum(levels.values()) / len(levels)},
            "levels": {lv: {"settled_rel": v} for lv, v in levels.items()},
        },
    }
    if hit is not None:
        row["failures"] = {"failed_per_episode": 1.0, "hit_failed_rate": hit}
    return row


def test_a_summary_is_the_mean_over_the_formations_that_ran():
    rows = [
        _row(1.0, levels={"1": 0.02}),
        _row(0.5, obstacle=0.3, vehicle=0.2, levels={"1": 0.04, "2": 0.1}),
        {"formation": "too wide", "refused": "the formation spans 580.0 m"},
    ]
    s = summarise(rows)
    assert (s["formations"], s["refused"]) == (2, 1)
    assert s["success"] == pytest.approx(0.75)
    assert s["obstacle"] == pytest.approx(0.15) and s["vehicle"] == pytest.approx(0.1)
    assert s["levels"] == {"1": pytest.approx(0.03), "2": pytest.approx(0.1)}
    assert s["hit_failed"] is None
    assert summarise([_row(1.0, hit=0.0), _row(1.0, hit=0.5)])["hit_failed"] == 0.25


def test_the_table_gives_the_seeds_spread_and_names_refused_rows():
    seeds = [summarise([_row(0.9)]), summarise([_row(0.7)])]
    refused = summarise([{"refused": "the safety shield cannot filter an actuation delay"}])
    rows = [
        {
            "suite": "bank",
            "policy": "ddpg (2 seeds)",
            "seeds": 2,
            "per_seed": seeds,
            "summary": summarise([_row(0.8)]),
        },
        {
            "suite": "delay",
            "policy": "ddpg + shield",
            "seeds": 2,
            "per_seed": [refused] * 2,
            "summary": refused,
        },
    ]
    lines = robustness_markdown(rows).splitlines()
    assert len(lines) == 4
    assert "| 80 (70–90) |" in lines[2]
    assert "| refused |" in lines[3]


def test_rows_for_a_policy_alone_and_behind_the_shield():
    rows = robustness_rows(
        {"classical": "classical"},
        ["failures"],
        num_layouts=1,
        config={
            "world": {"max_steps": 30},
            "disturbances": {"failure_earliest_time": 5.0, "failure_latest_time": 10.0},
        },
    )
    assert [r["policy"] for r in rows] == ["classical", "classical + shield"]
    assert [f["formation"] for f in rows[0]["per_formation"]][:2] == [
        "paper-5 1 failed",
        "paper-9 1 failed",
    ]
    lines = formation_markdown(rows).splitlines()
    assert lines[0] == "| suite | formation | classical | classical + shield |"
    assert len(lines) == 2 + 6 and lines[2].startswith("| failures | paper-5 1 failed | ")
    for r in rows:
        assert r["summary"]["formations"] == 6 and r["summary"]["hit_failed"] is not None
        assert 0.0 <= r["summary"]["success"] <= 1.0
