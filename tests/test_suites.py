import json
import math
import random

import pytest
import torch

from formation import LEFT, EnvConfig, Follower, Formation, FormationError
from formation.evaluation import evaluate
from formation.evaluation.cli import main
from formation.evaluation.suites import (
    DENSE,
    DENSE_BIG,
    RANDOM_SIZES,
    SUITES,
    SuiteEntry,
    refusal,
    run_suite,
    suite,
    suite_markdown,
)
from formation.sim.layouts import evaluation_bank

torch.set_num_threads(1)


# ------------------------------------------------------------------ Formation.random
def check_random_tree(tree: Formation, n: int, distances, bearings, max_depth=None) -> None:
    assert tree.num_vehicles == n
    assert tree.names == ["leader"] + [f"f{k}" for k in range(1, n)]
    for k, f in enumerate(tree.followers, start=1):
        assert distances[0] <= f.distance <= distances[1]
        assert bearings[0] <= abs(f.bearing) <= bearings[1]
        assert tree.parent_index[k - 1] < k  # drawn among the vehicles placed before it
    if max_depth is not None:
        assert tree.depth <= max_depth
    offsets = tree.nominal_offsets().double()
    gap = torch.cdist(offsets, offsets).fill_diagonal_(math.inf)
    assert float(gap.min()) >= tree.min_separation == 10.0


@pytest.mark.parametrize("seed, n", list(enumerate(RANDOM_SIZES)) + [(11, 2), (12, 40)])
def test_random_trees_are_valid_of_their_size_and_within_bounds(seed, n):
    tree = Formation.random(n, seed=seed)
    check_random_tree(tree, n, (15.0, 40.0), (math.pi / 2, math.pi))
    assert Formation.from_dict(tree.to_dict()) == tree


def test_random_tree_options_are_honoured():
    for seed in range(5):
        tree = Formation.random(
            20, seed=seed, distances=(20, 25), bearings=(0, math.pi), max_depth=2
        )
        check_random_tree(tree, 20, (20, 25), (0, math.pi), max_depth=2)
    anywhere = [
        f.bearing
        for s in range(5)
        for f in Formation.random(20, seed=s, bearings=(0, math.pi)).followers
    ]
    assert min(abs(b) for b in anywhere) < math.pi / 2  # some slots ahead of their parents
    assert any(b > 0 for b in anywhere) and any(b < 0 for b in anywhere)
    star = Formation.random(6, seed=0, max_depth=1)
    assert star.depth == 1


def test_random_trees_are_seeded_by_their_own_generator():
    state = random.getstate()
    torch_state = torch.random.get_rng_state()
    first = Formation.random(15, seed=4)
    assert random.getstate() == state and torch.equal(torch.random.get_rng_state(), torch_state)
    random.seed(123)
    torch.manual_seed(123)
    assert Formation.random(15, seed=4) == first  # the global generators do not matter
    others = {json.dumps(Formation.random(15, seed=s).to_dict()) for s in range(10)}
    assert len(others) == 10


def test_a_random_tree_without_room_names_the_follower():
    with pytest.raises(FormationError, match=r"follower f\d+ of 60 found no slot 10.0 m"):
        Formation.random(60, seed=0, max_depth=1)


@pytest.mark.parametrize(
    "kwargs",
    [
        {"num_vehicles": 1},
        {"num_vehicles": 2.5},
        {"num_vehicles": 5, "distances": (0.0, 10.0)},
        {"num_vehicles": 5, "distances": (30.0, 10.0)},
        {"num_vehicles": 5, "bearings": (0.0, 4.0)},
        {"num_vehicles": 5, "max_depth": 0},
        {"num_vehicles": 5, "max_tries": 0},
    ],
)
def test_random_tree_arguments_are_checked(kwargs):
    with pytest.raises(FormationError):
        Formation.random(**kwargs)


# ------------------------------------------------------------------ suites
def test_suites_list_what_they_claim():
    assert list(SUITES) == [
        "bank",
        "dense",
        "chains",
        "lines",
        "random-trees",
        "failures",
        "noise",
        "delay",
    ]
    presets = ["paper-3", "paper-5", "paper-9", "recursive-27"]
    assert [e.formation for e in suite("bank")] == [Formation.preset(p) for p in presets]
    assert all(not e.env for e in suite("bank"))
    dense = suite("dense")
    assert [e.formation for e in dense] == [Formation.preset(p) for p in presets] * 2
    assert [e.env for e in dense] == [DENSE] * 4 + [DENSE_BIG] * 4
    chains = suite("chains")
    assert [(e.formation.num_vehicles, e.formation.depth) for e in chains] == [
        (5, 4), (5, 4), (5, 4), (9, 8), (9, 8), (9, 8), (15, 14)
    ]  # fmt: skip
    assert {f.bearing for e in chains for f in e.formation.followers} == {math.pi, LEFT, -LEFT}
    lines = suite("lines")
    widths = [round(2 * e.formation.half_width()) for e in lines[:4]]
    assert widths == [80, 160, 240, 280]
    assert lines[4].formation == Formation.chain(5, 20.0, math.pi / 2)
    trees = suite("random-trees")
    assert [e.formation for e in trees] == [
        Formation.random(n, seed=i) for i, n in enumerate(RANDOM_SIZES)
    ]
    assert RANDOM_SIZES[0] == 3 and RANDOM_SIZES[-1] == 30
    with pytest.raises(ValueError, match="unknown suite 'sparse'"):
        suite("sparse")


def test_dense_layouts_are_fixed_seeded_banks_of_their_config():
    for changes, radii in ((DENSE, (8.0, 20.0)), (DENSE_BIG, (12.0, 30.0))):
        cfg = EnvConfig().replace(**changes)
        bank = evaluation_bank(cfg)[:50]
        assert torch.equal(bank, evaluation_bank(cfg)[:50])
        active = bank[..., 2] > 0
        assert bool(active.all())  # 12 discs in every layout
        assert bank.shape[1] == 12
        assert radii[0] <= float(bank[..., 2].min()) and float(bank[..., 2].max()) <= radii[1]
    assert not torch.equal(evaluation_bank(EnvConfig().replace(**DENSE))[:, :8], evaluation_bank())


# ------------------------------------------------------------------ refusal
def test_a_formation_too_big_for_the_map_is_refused_with_its_span():
    long = Formation.chain(30, 20.0)
    why = refusal(long, EnvConfig())
    assert "spans 580.0 m, more than the 498.0 m the map allows" in why
    with pytest.raises(FormationError, match="spans 580.0 m"):
        evaluate("classical", long, num_layouts=1)
    assert refusal(Formation.line(15), EnvConfig()) is None
    assert "spans 280.0 m" in refusal(Formation.line(15), EnvConfig().replace(map_half_size=120.0))


def test_vehicles_that_would_start_in_contact_are_refused():
    close = Formation(
        [Follower("a", "leader", 20.0, LEFT), Follower("b", "leader", 20.0, LEFT + 0.07)],
        min_separation=1.0,
    )
    assert "start 0.99 m apart, in contact" in refusal(close, EnvConfig())


def test_run_suite_rows_and_refusals():
    entries = [
        SuiteEntry("too long", Formation.chain(30)),
        SuiteEntry("vee dense", Formation.preset("paper-3"), DENSE),
    ]
    rows = run_suite("classical", entries, num_layouts=2, config={"world": {"max_steps": 5}})
    assert rows[0]["refused"].startswith("the formation spans 580.0 m")
    assert rows[0]["formation"] == "too long" and rows[0]["num_vehicles"] == 30
    ran = rows[1]
    assert ran["formation"] == "vee dense" and ran["num_layouts"] == 2 and ran["max_steps"] == 5
    assert ran["env"] == DENSE and ran["suite"] == "custom"
    text = suite_markdown(rows)
    assert "| classical | vee dense (3) | 2 |" in text
    assert "- refused: too long (30 vehicles): the formation spans 580.0 m" in text


# ------------------------------------------------------------------ command line
def test_cli_suite(tmp_path, capsys):
    out = tmp_path / "chains.json"
    argv = "--policy classical --suite chains --num-layouts 2 --max-steps 10 --shield --out"
    assert main([*argv.split(), str(out)]) == 0
    rows = json.loads(out.read_text())
    assert [r["formation"] for r in rows] == [e.label for e in suite("chains")]
    assert all(r["suite"] == "chains" and r["num_layouts"] == 2 for r in rows)
    assert "| classical + shield | chain-9 135° (9) | 2 |" in capsys.readouterr().out


def test_cli_suite_refusals_and_errors(capsys):
    argv = "--policy classical --suite lines --num-layouts 1 --max-steps 2"
    assert main([*argv.split(), "--env", "world.map_half_size=120"]) == 1
    captured = capsys.readouterr()
    assert "- refused: line-15 20 m (15 vehicles): the formation spans 280.0 m" in captured.out
    assert "error: suite lines: line-15 20 m refused" in captured.err
    with pytest.raises(SystemExit) as err:
        main([*argv.split(), "--formation", "paper-3"])
    assert err.value.code == 2
    assert "--suite evaluates its own formations" in capsys.readouterr().err
