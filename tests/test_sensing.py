"""The obstacle and neighbour blocks against a per-vehicle reference and a hand-made scene."""

import math

import numpy as np
import pytest
import torch

from formation.config import EnvConfig
from formation.sim.layouts import INACTIVE
from formation.sim.sensing import neighbour_features, obstacle_features

CFG = EnvConfig()


def reference_obstacles(pos, heading, obstacles, cfg):
    """One vehicle at a time, sorted in Python: (4K,) feature by feature."""
    rng, k = cfg.sensing.sensing_range, cfg.sensing.num_sensed_obstacles
    seen = []
    for ox, oy, r in obstacles:
        surface = math.hypot(ox - pos[0], oy - pos[1]) - r
        if r > 0 and surface < rng:
            seen.append((surface, ox - pos[0], oy - pos[1], r))
    seen.sort(key=lambda e: e[0])
    rows = []
    for surface, dx, dy, r in seen[:k]:
        c, s = math.cos(heading), math.sin(heading)
        rows.append((c * dx + s * dy, -s * dx + c * dy, surface, r))
    rows = [tuple(v / rng for v in row) for row in rows]
    rows += [(0.0, 0.0, 1.0, 0.0)] * (k - len(rows))
    return np.array(rows).T.reshape(-1)


def reference_neighbours(positions, headings, j, cfg):
    """Follower j (>= 1) of one formation: (3K',) feature by feature."""
    rng, k = cfg.sensing.sensing_range, cfg.sensing.num_sensed_neighbours
    px, py = positions[j]
    seen = sorted(
        (math.hypot(x - px, y - py), x - px, y - py)
        for i, (x, y) in enumerate(positions)
        if i != j and math.hypot(x - px, y - py) < rng
    )
    c, s = math.cos(headings[j]), math.sin(headings[j])
    rows = [((c * dx + s * dy) / rng, (-s * dx + c * dy) / rng, d / rng) for d, dx, dy in seen[:k]]
    rows += [(0.0, 0.0, 1.0)] * (k - len(rows))
    return np.array(rows).T.reshape(-1)


@pytest.mark.parametrize("num_obstacles", [1, 3, 8])
def test_obstacle_block_matches_reference(num_obstacles):
    gen = torch.Generator().manual_seed(num_obstacles)
    b, n = 16, 5
    pos = (torch.rand(b, n, 2, generator=gen) - 0.5) * 300
    heading = (torch.rand(b, n, generator=gen) - 0.5) * 2 * math.pi
    obstacles = torch.cat(
        (
            (torch.rand(b, num_obstacles, 2, generator=gen) - 0.5) * 400,
            8 + 12 * torch.rand(b, num_obstacles, 1, generator=gen),
        ),
        dim=-1,
    )
    if num_obstacles == 8:  # two inactive discs, as the layouts pad them
        obstacles[:, -2:] = torch.tensor([INACTIVE, INACTIVE, 0.0])
    block = obstacle_features(pos, heading, obstacles, CFG)
    assert block.shape == (b, n, 4 * CFG.sensing.num_sensed_obstacles)
    for e in range(b):
        for v in range(n):
            expected = reference_obstacles(
                pos[e, v].tolist(), float(heading[e, v]), obstacles[e].tolist(), CFG
            )
            np.testing.assert_allclose(block[e, v].numpy(), expected, atol=2e-6)


def test_obstacle_block_layout_in_a_hand_made_scene():
    # heading north: forward is +y, left is -x
    pos = torch.zeros(1, 1, 2)
    heading = torch.full((1, 1), math.pi / 2)
    obstacles = torch.tensor([[[0.0, 50.0, 10.0], [-30.0, 0.0, 5.0], [400.0, 0.0, 10.0]]])
    block = obstacle_features(pos, heading, obstacles, CFG)[0, 0]
    k = CFG.sensing.num_sensed_obstacles
    forward, left, surface, radius = block.view(4, k)
    # nearest surface first: the disc on the left (25 m), then the one ahead (40 m)
    torch.testing.assert_close(forward[:2], torch.tensor([0.0, 0.5]), atol=1e-6, rtol=0)
    torch.testing.assert_close(left[:2], torch.tensor([0.3, 0.0]), atol=1e-6, rtol=0)
    torch.testing.assert_close(surface, torch.tensor([0.25, 0.4, 1.0, 1.0]))
    torch.testing.assert_close(radius, torch.tensor([0.05, 0.1, 0.0, 0.0]))


@pytest.mark.parametrize("n", [2, 3, 9])
def test_neighbour_block_matches_reference(n):
    gen = torch.Generator().manual_seed(n)
    b = 16
    pos = (torch.rand(b, n, 2, generator=gen) - 0.5) * 200
    heading = (torch.rand(b, n, generator=gen) - 0.5) * 2 * math.pi
    block = neighbour_features(pos, heading, CFG)
    assert block.shape == (b, n - 1, 3 * CFG.sensing.num_sensed_neighbours)
    for e in range(b):
        for j in range(1, n):
            expected = reference_neighbours(pos[e].tolist(), heading[e].tolist(), j, CFG)
            np.testing.assert_allclose(block[e, j - 1].numpy(), expected, atol=2e-6)
