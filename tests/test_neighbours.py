"""The grid search of large formations gives exactly the pairwise path's events and blocks."""

import math

import pytest
import torch

from formation import Formation, FormationEnv
from formation.config import EnvConfig
from formation.sim.collisions import collision_codes
from formation.sim.events import Event
from formation.sim.neighbours import (
    GRID_MIN_VEHICLES,
    NEIGHBOUR_CELL,
    forced_search,
    nearest_others,
    use_grid,
    vehicle_hits,
)
from formation.sim.sensing import neighbour_features

R = 1.0  # vehicle radius, m


def both_paths(old_pos, pos, heading, config=None, codes=True):
    """(codes, block) by the pairwise path and by the grid (codes None without ``codes``)."""
    config = config or EnvConfig()
    b, n = pos.shape[:2]
    discs, surface = torch.zeros(b, 0, 3), torch.full((b, n), 1e9)
    out = []
    for path in ("pairwise", "grid"):
        with forced_search(path):
            code = collision_codes(old_pos, pos, discs, surface, None, R, 1e6) if codes else None
            out.append((code, neighbour_features(pos, heading, config)))
    return out


def assert_same(old_pos, pos, heading, config=None, codes=True):
    (code, block), (grid_code, grid_block) = both_paths(old_pos, pos, heading, config, codes)
    assert codes is False or torch.equal(code, grid_code)
    assert torch.equal(block, grid_block)
    return code, block


def moves(gen, pos, length):
    """``pos`` moved back by random steps of at most ``length`` m: the step's start."""
    angle = torch.rand(pos.shape[:2], generator=gen) * 2 * math.pi
    step = torch.rand(pos.shape[:2], generator=gen) * length
    return pos - torch.stack((step * angle.cos(), step * angle.sin()), -1)


def headings(gen, b, n):
    return (torch.rand(b, n, generator=gen) - 0.5) * 2 * math.pi


@pytest.mark.parametrize(("n", "side"), [(243, 300.0), (729, 520.0)])
def test_random_scenes(n, side):
    gen = torch.Generator().manual_seed(n)
    b = 2
    pos = (torch.rand(b, n, 2, generator=gen) - 0.5) * side
    pos[1] *= 10.0  # a sparse scene: empty neighbour slots, the outer rings
    old = moves(gen, pos, 10.0)
    codes, block = assert_same(old, pos, headings(gen, b, n))
    hit = codes == Event.VEHICLE
    assert hit[0].any() and not hit[0].all()  # some of both
    assert (block[1][..., -2:] == 1.0).any()  # some empty slots
    for k, rng in ((3, 100.0), (1, 30.0)):  # another K', a range within the first cells
        config = EnvConfig().replace(
            **{"sensing.num_sensed_neighbours": k, "sensing.sensing_range": rng}
        )
        assert_same(old, pos, headings(gen, b, n), config, codes=False)


def test_dense_cluster():
    gen = torch.Generator().manual_seed(1)
    b, n = 2, 243
    pos = torch.rand(b, n, 2, generator=gen) * 4.0 + 40.0  # every vehicle within a few metres
    codes, _ = assert_same(moves(gen, pos, 3.0), pos, headings(gen, b, n))
    assert (codes == Event.VEHICLE).all()


@pytest.mark.parametrize("spacing", [2 * R, NEIGHBOUR_CELL / 2, NEIGHBOUR_CELL, 100.0])
def test_lattices_on_cell_borders_with_ties(spacing):
    """Vehicles on a square lattice: on the cells' borders, each with 4 neighbours at the same
    distance (ties), at exactly 2 r (no collision) or exactly the sensing range (not sensed)."""
    b, n = 2, 243
    idx = torch.arange(n)
    lattice = torch.stack(((idx % 16).float(), (idx // 16).float()), -1) * spacing
    pos = torch.stack((lattice, lattice.flip(0) - 200.0))  # and another order of indices
    gen = torch.Generator().manual_seed(2)
    codes, block = assert_same(pos.clone(), pos, headings(gen, b, n))
    assert (codes == 0).all()
    config = EnvConfig().replace(**{"sensing.num_sensed_neighbours": 4})
    assert_same(pos.clone(), pos, headings(gen, b, n), config)


def test_ties_on_integer_positions():
    gen = torch.Generator().manual_seed(3)
    b, n = 3, 243
    pos = torch.randint(0, 80, (b, n, 2), generator=gen).float()  # many equal distances
    old = pos + torch.randint(-4, 5, (b, n, 2), generator=gen).float()
    for k in (2, 3):
        config = EnvConfig().replace(**{"sensing.num_sensed_neighbours": k})
        assert_same(old, pos, headings(gen, b, n), config)


def test_far_from_the_origin():
    """Coarse float32 positions (a 6 cm grid at 1e6 m): the cells' margins hold."""
    gen = torch.Generator().manual_seed(5)
    b, n = 2, 243
    pos = (torch.rand(b, n, 2, generator=gen) - 0.5) * 400 + 1e6
    pos[1] -= 2e6
    assert_same(moves(gen, pos, 10.0), pos, headings(gen, b, n))


def test_nearest_others_orders_ties_by_index():
    # follower 1 at the origin; vehicles 0, 2, 3 at 10 m, vehicle 4 at 5 m
    pos = torch.tensor([[[10.0, 0.0], [0.0, 0.0], [0.0, 10.0], [-10.0, 0.0], [0.0, -5.0]]])
    index, empty = nearest_others(pos, 3, 100.0)
    assert index[0, 0].tolist() == [4, 0, 2]
    assert not empty.any()


def test_non_finite_positions_fall_back_to_pairs():
    gen = torch.Generator().manual_seed(4)
    pos = (torch.rand(2, 100, 2, generator=gen) - 0.5) * 200
    pos[0, 5, 0] = float("nan")
    assert vehicle_hits(pos, pos, R) is None
    assert nearest_others(pos, 2, 100.0) is None
    (codes, block), (grid_codes, grid_block) = both_paths(pos, pos, headings(gen, 2, 100))
    assert torch.equal(codes, grid_codes)
    assert torch.equal(block.nan_to_num(7.0), grid_block.nan_to_num(7.0))


def test_env_steps_alike_on_both_paths():
    envs, out = {}, {}
    for path in ("pairwise", "grid"):
        with forced_search(path):
            env = FormationEnv(
                Formation.recursive(5),
                num_envs=2,
                obstacles=None,
                seed=5,
                world={"map_half_size": 500.0},
            )
            envs[path] = env
            td = env.reset()
            gen = torch.Generator().manual_seed(0)
            for _ in range(4):
                td["leader", "action"] = torch.rand(2, 1, 1, generator=gen) * 2 - 1
                td["followers", "action"] = torch.rand(2, 242, 2, generator=gen) * 2 - 1
                td = env.step_mdp(env.step(td))
            out[path] = td
    a, b = out["pairwise"], out["grid"]
    for key in a.keys(True, True):
        assert torch.equal(a[key], b[key]), key


def test_small_formations_search_every_pair():
    # the training and evaluation formations (3, 5, 9, 27 vehicles) keep the pairwise path
    assert GRID_MIN_VEHICLES > 27
    assert not any(use_grid(n) for n in (3, 5, 9, 27))
    assert use_grid(243) and use_grid(729)
    with forced_search("grid"):
        assert use_grid(3)
    assert not use_grid(3)
    with pytest.raises(ValueError, match="path"), forced_search("all pairs"):
        pass
