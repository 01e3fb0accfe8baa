"""The fixed-size local observations of SPEC.md §5.

Nothing here depends on the number of vehicles or on a vehicle's place in the tree: a follower
sees its own slot error, its parent's relative motion, the nearest obstacles and the nearest
other vehicles, so one follower policy fits every formation.
"""

from __future__ import annotations

from typing import NamedTuple

import torch

from formation.config import EnvConfig
from formation.geometry import body_components, smallest_k

__all__ = [
    "ObstacleOffsets",
    "obstacle_offsets",
    "pairwise_offsets",
    "obstacle_features",
    "sense_obstacles",
    "neighbour_features",
    "wall_features",
    "near_field_features",
    "leader_observation",
    "follower_observation",
    "leader_observation_size",
    "follower_observation_size",
    "OBSTACLE_FEATURES",
    "NEIGHBOUR_FEATURES",
    "WALL_FEATURES",
]

OBSTACLE_FEATURES = 4
"""Per sensed obstacle: centre (forward, left) / range, surface distance / range, radius / range."""
NEIGHBOUR_FEATURES = 3
"""Per sensed vehicle: relative position (forward, left) / range, distance / range."""
WALL_FEATURES = 6
"""The nearest vertical and horizontal map edge: nearest point (forward, left) / range and
distance / range, each."""


def leader_observation_size(config: EnvConfig) -> int:
    return (
        3
        + OBSTACLE_FEATURES * config.num_sensed_obstacles
        + int(config.leader_sees_half_width)
        + int(config.leader_sees_radius)
        + int(config.leader_sees_turn_range)
        + int(config.leader_sees_turn_rate)
    )


def follower_observation_size(config: EnvConfig) -> int:
    return (
        7
        + (2 if config.slot_error_scale > 0 else 0)
        + OBSTACLE_FEATURES * config.num_sensed_obstacles
        + NEIGHBOUR_FEATURES * config.num_sensed_neighbours
        + (WALL_FEATURES if config.follower_sees_walls else 0)
        + int(config.follower_sees_turn_rate)
        + (
            config.num_sensed_obstacles + config.num_sensed_neighbours
            if config.follower_near_field_scale > 0
            else 0
        )
        + (2 if config.slot_error_wide_scale > 0 else 0)
        + (2 if config.follower_sees_slot_velocity else 0)
    )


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
    (:data:`formation.scenario.INACTIVE`), so they are never sensed.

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
    rng, k = config.sensing_range, config.num_sensed_obstacles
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
    rng, k = config.sensing_range, config.num_sensed_neighbours
    n = position.shape[-2]
    px, py = pairwise if pairwise is not None else pairwise_offsets(position)
    px, py = px[:, 1:], py[:, 1:]  # rows: followers; p_follower - p_other
    itself = torch.zeros(n - 1, n, dtype=position.dtype, device=position.device)
    itself[torch.arange(n - 1), torch.arange(1, n)] = float("inf")
    dist_sq, index = smallest_k(_pad_last(torch.addcmul(px * px, py, py) + itself, k), k)
    index = index.clamp_max(n - 1)
    found = dist_sq < rng * rng
    scale = found.to(position.dtype) / -rng  # relative position = p_other - p_follower
    forward, left = body_components(
        torch.gather(px, -1, index),
        torch.gather(py, -1, index),
        torch.cos(heading[:, 1:]).unsqueeze(-1),
        torch.sin(heading[:, 1:]).unsqueeze(-1),
    )
    distance = dist_sq.sqrt().clamp_max(rng) / rng
    return torch.cat((forward * scale, left * scale, distance), dim=-1)


def wall_features(position: torch.Tensor, heading: torch.Tensor, config: EnvConfig) -> torch.Tensor:
    """The nearest vertical (x = ±map_half_size) and horizontal (y = ±map_half_size) map edge.

    Args:
        position: ``(B, n, 2)`` world frame, m; heading: ``(B, n)`` rad.

    Returns:
        ``(B, n, 6)``: forward and left components of the nearest point of the nearest vertical
        edge in the body frame / range, of the nearest point of the nearest horizontal edge, then
        the two distances / range (inside the map: ``map_half_size - |x|`` and
        ``map_half_size - |y|``). An edge farther than the sensing range reads forward 0, left 0,
        distance 1.
    """
    rng, half = config.sensing_range, config.map_half_size
    x, y = position[..., 0], position[..., 1]
    gap_x, gap_y = half - x.abs(), half - y.abs()
    # the nearest edge point lies straight out along x (or y), on the side of the nearer edge
    # (outside the map, at an out-of-map end, gap < 0 and the point lies behind the vehicle)
    to_x = torch.where(x >= 0, gap_x, -gap_x) * (gap_x < rng) / rng
    to_y = torch.where(y >= 0, gap_y, -gap_y) * (gap_y < rng) / rng
    cos, sin = torch.cos(heading), torch.sin(heading)
    zero = torch.zeros_like(to_x)
    fx, lx = body_components(to_x, zero, cos, sin)
    fy, ly = body_components(zero, to_y, cos, sin)
    return torch.stack(
        (fx, lx, fy, ly, gap_x.clamp_max(rng) / rng, gap_y.clamp_max(rng) / rng), dim=-1
    )


def near_field_features(
    obstacle_block: torch.Tensor, neighbour_block: torch.Tensor, config: EnvConfig
) -> torch.Tensor:
    """``exp(-gap / follower_near_field_scale)`` for each sensed obstacle and vehicle.

    The gaps are read back from the blocks, so the features follow their order (nearest
    first): to an obstacle, its surface distance - vehicle_radius; to a vehicle, the distance
    between the two positions - 2 vehicle_radius; clamped at 0 (touching or inside: 1).

    Args:
        obstacle_block: ``(B, N, 4 K)`` (:func:`obstacle_features`).
        neighbour_block: ``(B, N, 3 K')`` (:func:`neighbour_features`).

    Returns:
        ``(B, N, K + K')``: the K obstacles, then the K' vehicles; 0 where nothing is sensed.
    """
    rng, r, s = config.sensing_range, config.vehicle_radius, config.follower_near_field_scale
    k, k2 = config.num_sensed_obstacles, config.num_sensed_neighbours
    surface = obstacle_block[..., 2 * k : 3 * k]  # / range; 1: nothing sensed
    distance = neighbour_block[..., 2 * k2 : 3 * k2]
    gap = torch.cat(
        ((surface * rng - r).clamp_min(0.0), (distance * rng - 2 * r).clamp_min(0.0)), -1
    )
    sensed = torch.cat((surface, distance), -1) < 1.0
    return torch.exp(-gap / s) * sensed


def leader_observation(
    position: torch.Tensor,
    heading: torch.Tensor,
    target: torch.Tensor,
    initial_distance: torch.Tensor,
    obstacle_block: torch.Tensor,
    half_width: torch.Tensor | None,
    config: EnvConfig,
    radius: torch.Tensor | None = None,
    turn_range: torch.Tensor | None = None,
    turn_rate: torch.Tensor | None = None,
) -> torch.Tensor:
    """Leader: distance to target / initial distance, sin and cos of the target's bearing in the
    body frame, the obstacle block (and optionally the formation's half-width and radius /
    range, its turn range / leader_max_turn_rate, its turn rate / its turn range).

    Args:
        position: ``(B, 1, 2)``; heading: ``(B, 1)``; target: ``(2,)``;
        initial_distance: ``(B, 1)`` m; obstacle_block: ``(B, 1, K*4)``;
        half_width, radius: ``(B, 1)`` m or None; turn_range, turn_rate: ``(B, 1)`` rad/s or
        None.

    Returns:
        ``(B, 1, leader_observation_size(config))``.
    """
    to_target = target - position
    dx, dy = to_target[..., 0], to_target[..., 1]
    dist = torch.addcmul(dx * dx, dy, dy).sqrt_()
    bearing = torch.atan2(dy, dx) - heading
    parts = [
        (dist / initial_distance).unsqueeze(-1),
        torch.sin(bearing).unsqueeze(-1),
        torch.cos(bearing).unsqueeze(-1),
        obstacle_block,
    ]
    if config.leader_sees_half_width:
        parts.append((half_width / config.sensing_range).unsqueeze(-1))
    if config.leader_sees_radius:
        parts.append((radius / config.sensing_range).unsqueeze(-1))
    if config.leader_sees_turn_range:
        parts.append((turn_range / config.leader_max_turn_rate).unsqueeze(-1))
    if config.leader_sees_turn_rate:
        parts.append((turn_rate / turn_range).unsqueeze(-1))
    return torch.cat(parts, dim=-1)


def _tanh_pair(forward: torch.Tensor, left: torch.Tensor, scale: float) -> list[torch.Tensor]:
    """``tanh(forward / scale)`` and ``tanh(left / scale)``, each ``(..., 1)``; scale in m."""
    return [torch.tanh(forward / scale).unsqueeze(-1), torch.tanh(left / scale).unsqueeze(-1)]


def follower_observation(
    slot_error_world: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    parent_heading: torch.Tensor,
    parent_speed: torch.Tensor,
    parent_turn_fraction: torch.Tensor,
    distance: torch.Tensor,
    obstacle_block: torch.Tensor,
    neighbour_block: torch.Tensor,
    config: EnvConfig,
    wall_block: torch.Tensor | None = None,
    turn_fraction: torch.Tensor | None = None,
    near_field_block: torch.Tensor | None = None,
    slot_velocity: torch.Tensor | None = None,
) -> torch.Tensor:
    """Follower: slot error ``p* - p`` in the body frame / d, sin and cos of ``psi_P - psi``,
    ``(v_P - v) / v_max``, ``v / v_max``, the parent's last turn rate / its limit, the obstacle
    block, the neighbour block, when ``slot_error_scale > 0`` ``tanh(error /
    slot_error_scale)`` in the body frame, when ``follower_sees_walls`` the wall block and,
    when ``follower_sees_turn_rate``, its own last turn rate / its limit and, when
    ``follower_near_field_scale > 0``, the near-field block and, when ``slot_error_wide_scale >
    0``, ``tanh(error / slot_error_wide_scale)`` in the body frame and, when
    ``follower_sees_slot_velocity``, the slot's velocity relative to the follower's in the body
    frame / v_max.

    Args:
        slot_error_world: ``(B, N, 2)`` m; heading, speed, parent_heading, parent_speed,
            parent_turn_fraction: ``(B, N)``; distance: ``(N,)`` m;
        obstacle_block: ``(B, N, K*4)``; neighbour_block: ``(B, N, K'*3)``;
        wall_block: ``(B, N, 6)`` (:func:`wall_features`), required when
            ``config.follower_sees_walls``.
        turn_fraction: ``(B, N)`` the follower's own last turn rate / its limit, required when
            ``config.follower_sees_turn_rate``.
        near_field_block: ``(B, N, K + K')`` (:func:`near_field_features`), required when
            ``config.follower_near_field_scale > 0``.
        slot_velocity: ``(B, N, 2)`` the slots' velocity, world frame, m/s, required when
            ``config.follower_sees_slot_velocity``.

    Returns:
        ``(B, N, follower_observation_size(config))``.
    """
    vmax = config.follower_max_speed
    rel_heading = parent_heading - heading
    forward, left = body_components(
        slot_error_world[..., 0], slot_error_world[..., 1], torch.cos(heading), torch.sin(heading)
    )
    parts = [
        forward / distance,
        left / distance,
        torch.sin(rel_heading),
        torch.cos(rel_heading),
        (parent_speed - speed) / vmax,
        speed / vmax,
        parent_turn_fraction,
    ]
    parts = [p.unsqueeze(-1) for p in parts] + [obstacle_block, neighbour_block]
    if config.slot_error_scale > 0:  # last, so that the other features keep their places
        parts += _tanh_pair(forward, left, config.slot_error_scale)
    if config.follower_sees_walls:
        if wall_block is None:
            raise ValueError("config.follower_sees_walls needs the wall_block")
        parts.append(wall_block)
    if config.follower_sees_turn_rate:
        if turn_fraction is None:
            raise ValueError("config.follower_sees_turn_rate needs the turn_fraction")
        parts.append(turn_fraction.unsqueeze(-1))
    if config.follower_near_field_scale > 0:
        if near_field_block is None:
            raise ValueError("config.follower_near_field_scale needs the near_field_block")
        parts.append(near_field_block)
    if config.slot_error_wide_scale > 0:
        parts += _tanh_pair(forward, left, config.slot_error_wide_scale)
    if config.follower_sees_slot_velocity:
        if slot_velocity is None:
            raise ValueError("config.follower_sees_slot_velocity needs the slot_velocity")
        cos, sin = torch.cos(heading), torch.sin(heading)
        forward_v, left_v = body_components(
            slot_velocity[..., 0] - speed * cos, slot_velocity[..., 1] - speed * sin, cos, sin
        )
        parts += [(forward_v / vmax).unsqueeze(-1), (left_v / vmax).unsqueeze(-1)]
    return torch.cat(parts, dim=-1)
