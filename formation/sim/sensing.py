"""What a vehicle senses of obstacles and other vehicles (docs/task.md, *Observations*).

Fixed-size blocks: the nearest ``K`` obstacles and ``K'`` vehicles within the sensing range,
nearest first, in the vehicle's body frame. Nothing here depends on the number of vehicles or
on a vehicle's place in the tree, so one follower policy fits every formation.
:mod:`formation.sim.features` assembles the observations from these blocks.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from formation.config import EnvConfig
from formation.sim.geometry import body_components, smallest_k
from formation.sim.neighbours import nearest_others, use_grid

__all__ = [
    "ObstacleOffsets",
    "Senses",
    "obstacle_offsets",
    "pairwise_offsets",
    "obstacle_features",
    "sense_obstacles",
    "neighbour_features",
    "OBSTACLE_FEATURES",
    "NEIGHBOUR_FEATURES",
]

OBSTACLE_FEATURES = 4
"""Per sensed obstacle: centre (forward, left) / range, surface distance / range, radius / range."""
NEIGHBOUR_FEATURES = 3
"""Per sensed vehicle: relative position (forward, left) / range, distance / range."""


class ObstacleOffsets(NamedTuple):
    """Every vehicle's offset to every obstacle centre: ``(B, n, M)`` each, world frame, m."""

    x: torch.Tensor
    y: torch.Tensor
    distance: torch.Tensor


def obstacle_offsets(position: torch.Tensor, obstacles: torch.Tensor) -> ObstacleOffsets:
    """Every vehicle's offset to every obstacle centre, and its length.

    Args:
        position: ``(B, n, 2)`` world frame, m.
        obstacles: ``(B, M, 3)`` discs ``(x, y, r)``, m.

    Returns:
        :class:`ObstacleOffsets`, ``(B, n, M)`` tensors. The env computes them once per step for
        both the collision test and the observations.
    """
    x = obstacles[:, None, :, 0] - position[:, :, 0, None]
    y = obstacles[:, None, :, 1] - position[:, :, 1, None]
    return ObstacleOffsets(x, y, torch.addcmul(x * x, y, y).sqrt_())


def _pad_last(values: torch.Tensor, k: int) -> torch.Tensor:
    """Pads the last axis with +inf up to ``k`` entries."""
    m = values.shape[-1]
    if m >= k:
        return values
    return torch.cat((values, values.new_full((*values.shape[:-1], k - m), float("inf"))), -1)


def obstacle_features(
    position: torch.Tensor,
    heading: torch.Tensor,
    obstacles: torch.Tensor,
    config: EnvConfig,
    offsets: ObstacleOffsets | None = None,
) -> torch.Tensor:
    """The nearest ``K = num_sensed_obstacles`` obstacles within range, nearest surface first.

    Inactive discs (padding, cleared starts) lie far beyond the sensing range
    (:data:`formation.sim.layouts.INACTIVE`), so they are never sensed.

    Args:
        position: ``(B, n, 2)`` world frame, m.
        heading: ``(B, n)`` rad.
        obstacles: ``(B, M, 3)`` discs ``(x, y, r)``, m.
        offsets: :func:`obstacle_offsets` of these positions, when already computed.

    Returns:
        ``(B, n, 4 K)``, feature by feature, each over the K obstacles nearest first: K forward
        and K left components of the centre in the body frame / range, K surface distances /
        range, K radii / range. An empty entry ("nothing there") is forward 0, left 0,
        surface 1, radius 0.
    """
    return sense_obstacles(position, heading, obstacles, config, offsets)[0]


def sense_obstacles(
    position: torch.Tensor,
    heading: torch.Tensor,
    obstacles: torch.Tensor,
    config: EnvConfig,
    offsets: ObstacleOffsets | None = None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`obstacle_features` and each vehicle's distance to the nearest obstacle surface.

    Returns:
        ``(block, nearest)``: ``(B, n, 4 K)`` as :func:`obstacle_features`, and ``(B, n)`` the
        distance from each vehicle's position to the nearest disc surface, m (negative inside a
        disc; the env's collision test reuses it).
    """
    rng, k = config.sensing.sensing_range, config.sensing.num_sensed_obstacles
    off = offsets if offsets is not None else obstacle_offsets(position, obstacles)
    radius = obstacles[:, None, :, 2].expand(off.distance.shape)
    surface, index = smallest_k(_pad_last(off.distance - radius, k), k)
    index = index.clamp_max(radius.shape[-1] - 1)
    scale = (surface < rng).to(surface.dtype) / rng  # 0 where nothing is sensed
    forward, left = body_components(
        torch.gather(off.x, -1, index),
        torch.gather(off.y, -1, index),
        torch.cos(heading).unsqueeze(-1),
        torch.sin(heading).unsqueeze(-1),
    )
    block = torch.cat(
        (
            forward * scale,
            left * scale,
            surface.clamp_max(rng) / rng,
            torch.gather(radius, -1, index) * scale,
        ),
        dim=-1,
    )
    return block, surface[..., 0]


def pairwise_offsets(position: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """``p_i - p_j`` for every pair of vehicles: ``(x, y)``, ``(B, n, n)`` each, m."""
    x, y = position[..., 0], position[..., 1]
    return x.unsqueeze(-1) - x.unsqueeze(-2), y.unsqueeze(-1) - y.unsqueeze(-2)


def neighbour_features(
    position: torch.Tensor,
    heading: torch.Tensor,
    config: EnvConfig,
    pairwise: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """Every follower's nearest ``K' = num_sensed_neighbours`` other vehicles within range.

    Of two vehicles at the same distance, the lower index comes first. Formations of
    :data:`~formation.sim.neighbours.GRID_MIN_VEHICLES` or more search a grid
    (:func:`~formation.sim.neighbours.nearest_others`), smaller ones every pair; both give the
    same block.

    Args:
        position: ``(B, n, 2)`` all vehicles, the leader first, m.
        heading: ``(B, n)`` rad.
        pairwise: :func:`pairwise_offsets` of these positions, when already computed.

    Returns:
        ``(B, n - 1, 3 K')`` for the followers, feature by feature, each over the K' nearest
        vehicles nearest first: K' forward and K' left components of their position relative
        to the follower in its body frame / range, K' distances / range. An empty entry is
        forward 0, left 0, distance 1.
    """
    rng, k = config.sensing.sensing_range, config.sensing.num_sensed_neighbours
    n = position.shape[-2]
    nearest = nearest_others(position, k, rng) if use_grid(n) else None
    if nearest is not None:
        index, empty = nearest
        x, y = position[..., 0], position[..., 1]
        b = index.shape[0]
        px = x[:, 1:].unsqueeze(-1) - x.gather(1, index.view(b, -1)).view(index.shape)
        py = y[:, 1:].unsqueeze(-1) - y.gather(1, index.view(b, -1)).view(index.shape)
        itself = torch.where(empty, torch.inf, 0.0)
        return _neighbour_block(px, py, torch.addcmul(px * px, py, py) + itself, heading, rng)
    px, py = pairwise if pairwise is not None else pairwise_offsets(position)
    px, py = px[:, 1:], py[:, 1:]  # rows: followers; p_follower - p_other
    itself = torch.zeros(n - 1, n, dtype=position.dtype, device=position.device)
    itself[torch.arange(n - 1), torch.arange(1, n)] = float("inf")
    values = _pad_last(torch.addcmul(px * px, py, py) + itself, k)
    if k <= 2:  # ties: the first minimum, the lower index
        dist_sq, index = smallest_k(values, k)
    else:  # a stable sort, for the same order of ties
        index = torch.sort(values, dim=-1, stable=True).indices[..., :k]
        dist_sq = torch.gather(values, -1, index)
    index = index.clamp_max(n - 1)
    return _neighbour_block(
        torch.gather(px, -1, index), torch.gather(py, -1, index), dist_sq, heading, rng
    )


def _neighbour_block(
    px: torch.Tensor, py: torch.Tensor, dist_sq: torch.Tensor, heading: torch.Tensor, rng: float
) -> torch.Tensor:
    """The neighbour block from the sensed vehicles' ``p_follower - p_other`` ``(B, N, K')``
    each (m) and their squared distances (m^2, ``inf`` or beyond ``rng ** 2``: nothing)."""
    found = dist_sq < rng * rng
    scale = found.to(px.dtype) / -rng  # relative position = p_other - p_follower
    forward, left = body_components(
        px, py, torch.cos(heading[:, 1:]).unsqueeze(-1), torch.sin(heading[:, 1:]).unsqueeze(-1)
    )
    distance = dist_sq.sqrt().clamp_max(rng) / rng
    return torch.cat((forward * scale, left * scale, distance), dim=-1)


class Senses(NamedTuple):
    """What every vehicle senses of the obstacles and the other vehicles at one state."""

    offsets: ObstacleOffsets
    """``(B, n, M)`` each vehicle's offsets to every obstacle centre."""
    obstacle_block: torch.Tensor
    """``(B, n, 4 K)`` the nearest obstacles' features."""
    nearest_surface: torch.Tensor
    """``(B, n)`` distance to the nearest obstacle surface, m."""
    pairwise: tuple[torch.Tensor, torch.Tensor] | None
    """``(B, n, n)`` x and y of ``p_i - p_j``, m (None: computed when needed)."""
