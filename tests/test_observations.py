"""The obstacle, neighbour and wall blocks against a per-vehicle reference and hand-made scenes."""

import math

import numpy as np
import pytest
import torch

from formation.config import EnvConfig
from formation.observations import (
    near_field_features,
    neighbour_features,
    obstacle_features,
    wall_features,
)
from formation.scenario import INACTIVE

CFG = EnvConfig()


def reference_obstacles(pos, heading, obstacles, cfg):
    """One vehicle at a time, sorted in Python: (4K,) feature by feature."""
    rng, k = cfg.sensing_range, cfg.num_sensed_obstacles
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
    rng, k = cfg.sensing_range, cfg.num_sensed_neighbours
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
    assert block.shape == (b, n, 4 * CFG.num_sensed_obstacles)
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
    k = CFG.num_sensed_obstacles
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
    assert block.shape == (b, n - 1, 3 * CFG.num_sensed_neighbours)
    for e in range(b):
        for j in range(1, n):
            expected = reference_neighbours(pos[e].tolist(), heading[e].tolist(), j, CFG)
            np.testing.assert_allclose(block[e, j - 1].numpy(), expected, atol=2e-6)


def test_wall_block_in_a_hand_made_scene():
    """Near the east edge heading north, in the south-west corner heading east, mid-map."""
    pos = torch.tensor([[[240.0, 0.0], [-245.0, -230.0], [0.0, 0.0]]])
    heading = torch.tensor([[math.pi / 2, 0.0, 1.0]])
    block = wall_features(pos, heading, CFG)
    assert block.shape == (1, 3, 6)
    expected = [
        # edge x = 250 is 10 m east: to the right of a vehicle heading north; y edges out of range
        [0.0, -0.1, 0.0, 0.0, 0.1, 1.0],
        # edge x = -250 is 5 m behind, edge y = -250 is 20 m to the right
        [-0.05, 0.0, 0.0, -0.2, 0.05, 0.2],
        # nothing within the 100 m range
        [0.0, 0.0, 0.0, 0.0, 1.0, 1.0],
    ]
    np.testing.assert_allclose(block[0].numpy(), expected, atol=1e-6)


def test_near_field_block_in_a_hand_made_scene():
    """exp(-gap / 10 m) to the disc's surface and to the other vehicles' discs, nearest first."""
    cfg = EnvConfig(follower_near_field_scale=10.0)
    # vehicle 1 (a follower) at the origin heading east; vehicle 0 12 m north of it, vehicle
    # 2 inside its disc (1.5 m east); a 5 m disc whose surface is 14 m west, one out of range
    pos = torch.tensor([[[0.0, 12.0], [0.0, 0.0], [1.5, 0.0]]])
    heading = torch.zeros(1, 3)
    obstacles = torch.tensor([[[-19.0, 0.0, 5.0], [300.0, 0.0, 10.0]]])
    block = near_field_features(
        obstacle_features(pos, heading, obstacles, cfg)[:, 1:],
        neighbour_features(pos, heading, cfg),
        cfg,
    )
    assert block.shape == (1, 2, cfg.num_sensed_obstacles + cfg.num_sensed_neighbours)
    r = cfg.vehicle_radius
    # follower 1: the disc at 14 - r; then nothing; vehicle 2 touching (gap 0); vehicle 0 at 12 - 2r
    expected = [math.exp(-(14.0 - r) / 10.0), 0.0, 0.0, 0.0, 1.0, math.exp(-(12.0 - 2 * r) / 10.0)]
    np.testing.assert_allclose(block[0, 0].numpy(), expected, atol=1e-6)
    with pytest.raises(ValueError, match="follower_near_field_scale must be >= 0"):
        EnvConfig(follower_near_field_scale=-1.0)
