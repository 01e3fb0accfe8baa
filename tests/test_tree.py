import json
import math
from pathlib import Path

import pytest
import torch

from formation import LEFT, RIGHT, Follower, Formation, FormationError
from formation.tree import PRESETS, subtree_radius


def test_paper9_worked_check():
    f = Formation.preset("paper-9")
    offsets = f.nominal_offsets()
    expected = {
        "f1": (-14.14, -14.14),
        "f2": (14.14, -14.14),
        "l1": (-28.28, -28.28),
        "l2": (28.28, -28.28),
        "f3": (-42.43, -42.43),
        "f4": (-14.14, -42.43),
        "f5": (14.14, -42.43),
        "f6": (42.43, -42.43),
    }
    for name, xy in expected.items():
        got = offsets[f.names.index(name)]
        assert torch.allclose(got, torch.tensor(xy), atol=1e-2), name
    # the same through the slot law from actual poses: everyone in its nominal slot, heading north
    pos = offsets.unsqueeze(0)
    heading = torch.full((1, f.num_vehicles), math.pi / 2)
    assert torch.allclose(f.slots(pos, heading)[0], offsets[1:], atol=1e-3)


def test_paper_presets_are_prefixes_of_paper9():
    p9 = Formation.preset("paper-9")
    for n in (3, 5):
        f = Formation.preset(f"paper-{n}")
        assert f.num_vehicles == n
        assert f.followers == p9.followers[: n - 1]


def test_preset_initial_positions_match_the_paper_table():
    from formation import FormationEnv

    env = FormationEnv("paper-9", num_envs=1, obstacles=[])
    table = [
        (-200, -200),
        (-210, -210),
        (-190, -210),
        (-220, -220),
        (-180, -220),
        (-230, -230),
        (-210, -230),
        (-190, -230),
        (-170, -230),
    ]
    assert torch.allclose(env.starts, torch.tensor(table, dtype=torch.float32), atol=1e-3)


def test_recursive_pattern():
    assert Formation.recursive(1) == Formation.preset("paper-3")
    r2 = Formation.recursive(2)
    p9 = Formation.preset("paper-9")
    assert torch.equal(r2.parent_index, p9.parent_index)
    assert torch.allclose(r2.nominal_offsets(), p9.nominal_offsets())
    r3 = Formation.recursive(3)
    assert r3.num_vehicles == 27 and r3.depth == 3
    assert Formation.recursive(4).num_vehicles == 81
    off = r3.nominal_offsets()
    gap = torch.cdist(off, off) + torch.eye(27) * 1e9
    assert float(gap.min()) > 19.9


def test_arbitrary_tree_bearings_and_levels():
    f = Formation(
        [
            Follower("a", "leader", 10.0, math.pi / 2),  # line abreast, left
            Follower("b", "a", 10.0, math.pi),  # column behind a
            Follower("c", "b", 5.0, -math.pi / 2),
        ]
    )
    off = f.nominal_offsets()
    assert torch.allclose(off[1], torch.tensor([-10.0, 0.0]), atol=1e-5)
    assert torch.allclose(off[2], torch.tensor([-10.0, -10.0]), atol=1e-5)
    assert torch.allclose(off[3], torch.tensor([-5.0, -10.0]), atol=1e-5)
    assert f.levels.tolist() == [1, 2, 3]


def test_followers_may_be_listed_before_their_parent():
    f = Formation([Follower("b", "a", 20.0, LEFT), Follower("a", "leader", 20.0, RIGHT)])
    assert f.names == ["leader", "b", "a"]
    assert f.parent_index.tolist() == [2, 0]


@pytest.mark.parametrize(
    "followers, match",
    [
        ([Follower("leader", "leader", 20, LEFT)], "leader's name"),
        (
            [Follower("a", "leader", 20, LEFT), Follower("a", "leader", 20, RIGHT)],
            "two vehicles are named 'a'",
        ),
        ([Follower("a", "ghost", 20, LEFT)], "'a': unknown parent 'ghost'"),
        ([Follower("a", "b", 20, LEFT), Follower("b", "a", 20, RIGHT)], "cycle"),
        ([Follower("a", "a", 20, LEFT)], "cycle"),
        ([Follower("a", "leader", 0.0, LEFT)], "'a': slot distance must be > 0"),
        ([Follower("a", "leader", -3.0, LEFT)], "'a': slot distance must be > 0"),
        (
            [Follower("a", "leader", 20, LEFT), Follower("b", "leader", 20, LEFT + 0.01)],
            "slots of 'a' and 'b' overlap",
        ),
        ([], "at least one follower"),
    ],
)
def test_invalid_formations_name_the_problem(followers, match):
    with pytest.raises(FormationError, match=match):
        Formation(followers)


def test_unknown_preset():
    with pytest.raises(FormationError, match="unknown formation preset 'paper-7'.*paper-9"):
        Formation.preset("paper-7")


def test_files_round_trip(tmp_path):
    yaml_file = tmp_path / "f.yaml"
    yaml_file.write_text(
        "followers:\n"
        "  - {name: f1, parent: leader, distance: 20, type: left}\n"
        "  - {name: f2, parent: leader, distance: 20, type: right}\n"
    )
    assert Formation.from_file(yaml_file) == Formation.preset("paper-3")
    json_file = tmp_path / "f.json"
    json_file.write_text(json.dumps(Formation.preset("paper-9").to_dict()))
    assert Formation.from_file(json_file) == Formation.preset("paper-9")


@pytest.mark.parametrize(
    "data, match",
    [
        (
            {"followers": [{"name": "f1", "parent": "leader", "distance": 20, "type": "up"}]},
            "type must be 'left' or 'right'",
        ),
        (
            {"followers": [{"name": "f1", "parent": "leader", "distance": "far", "type": "left"}]},
            "'distance' must be a number",
        ),
        (
            {"followers": [{"name": "f1", "parent": "leader", "distanse": 20, "type": "left"}]},
            "unknown key",
        ),
        ({"followers": [{"name": "f1", "parent": "leader", "type": "left"}]}, "missing 'distance'"),
        (
            {"followers": [{"name": "f1", "parent": "nobody", "distance": 20, "type": "left"}]},
            "unknown parent 'nobody'",
        ),
        ({"followers": [{"name": "f1", "parent": "leader", "distance": 20}]}, "exactly one of"),
        ({"folowers": []}, "unknown formation key"),
    ],
)
def test_invalid_files(tmp_path, data, match):
    path = tmp_path / "bad.json"
    path.write_text(json.dumps(data))
    with pytest.raises(FormationError, match=match):
        Formation.from_file(path)


def test_half_width_and_radius_of_paper_9():
    f = Formation.preset("paper-9")
    assert math.isclose(f.half_width(), 42.43, abs_tol=1e-2)  # F3 / F6, 3 x 20 / sqrt 2
    assert math.isclose(f.radius(), math.hypot(42.43, 42.43), abs_tol=1e-2)


def test_subtree_radius_is_the_farthest_descendant_of_each_vehicle():
    """paper-9: the leader reaches l1's children 60 m out along the same bearing, l1 / l2 their
    children 20 m out, leaves nothing; recursive-27's 80 m followers reach 60 m (the 20 m
    followers of their 40 m followers). Two trees in one batch keep their own parents."""
    p9, r27 = Formation.preset("paper-9"), Formation.preset("recursive-27")
    got = subtree_radius(p9.nominal_offsets()[None], p9.parent_index[None], p9.depth)[0]
    torch.testing.assert_close(got, torch.tensor([60.0, 0, 0, 20, 20, 0, 0, 0, 0]))
    got = subtree_radius(r27.nominal_offsets()[None], r27.parent_index[None], r27.depth)[0]
    assert got[9].item() == pytest.approx(60.0) and got[10].item() == pytest.approx(60.0)
    assert got[13].item() == pytest.approx(20.0) and (got[got > 0].numel() == 9)
    flat = Formation.preset("paper-5")  # every follower under the leader
    points = p9.nominal_offsets()[:5]  # any points: the radius is a distance between rows
    both = subtree_radius(
        torch.stack((points, flat.nominal_offsets())),
        torch.stack((torch.tensor([0, 0, 0, 3]), flat.parent_index)),  # vehicle 4 under 3
        2,
    )
    assert both[0, 3].item() == pytest.approx(float((points[3] - points[4]).norm()))
    assert both[0, 0].item() == pytest.approx(float(points.norm(dim=-1).max()))
    assert both[1, 1:].abs().max() == 0


@pytest.mark.parametrize(
    "path", sorted((Path(__file__).resolve().parents[1] / "recipes" / "formations").glob("*.yaml"))
)
def test_shipped_formation_files_are_none_of_the_presets(path):
    """The recipe trains and selects on these files; the presets are what it evaluates on."""
    shipped = Formation.from_file(path)
    slots = shipped.nominal_offsets()
    for name in PRESETS:
        preset = Formation.preset(name)
        if preset.num_vehicles == shipped.num_vehicles:
            same = torch.allclose(
                preset.nominal_offsets().sort(dim=0).values, slots.sort(dim=0).values, atol=0.5
            )
            assert not same, f"{path.name} has the slots of {name}"


def test_chain_follows_the_previous_vehicle():
    chain = Formation.chain(5, 25.0, LEFT)
    assert [f.parent for f in chain.followers] == ["leader", "f1", "f2", "f3"]
    assert chain.depth == 4 and chain.levels.tolist() == [1, 2, 3, 4]
    step = 25.0 / math.sqrt(2)
    expected = torch.tensor([[-k * step, -k * step] for k in range(5)])
    assert torch.allclose(chain.nominal_offsets(), expected, atol=1e-3)
    assert Formation.chain(3).nominal_offsets()[:, 1].tolist() == [0.0, -20.0, -40.0]
    with pytest.raises(FormationError, match="integer >= 2 vehicles"):
        Formation.chain(1)


@pytest.mark.parametrize("n", [2, 3, 4, 9])
def test_line_abreast_spreads_both_ways_from_the_leader(n):
    line = Formation.line(n, 30.0)
    offsets = line.nominal_offsets()
    assert torch.allclose(offsets[:, 1], torch.zeros(n), atol=1e-4)  # all abreast
    xs = sorted(round(float(x)) for x in offsets[:, 0])
    assert xs == sorted(30 * ((k + 1) // 2) * (-1) ** k for k in range(n))  # f1 left (west)
    for f in line.followers:  # each follows its inner neighbour
        inner = line.names.index(f.parent)
        assert abs(float(offsets[inner, 0])) == pytest.approx(
            abs(float(offsets[line.names.index(f.name), 0])) - 30.0, abs=1e-3
        )
    assert line.half_width() == pytest.approx(30.0 * (n // 2), abs=1e-3)
