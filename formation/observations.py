"""The fixed-size local observations of SPEC.md §5.

Nothing here depends on the number of vehicles or on a vehicle's place in the tree: a follower
sees its own slot error, its parent's relative motion, the nearest obstacles and the nearest
other vehicles, so one follower policy fits every formation.
"""

from __future__ import annotations

import torch

from formation.config import EnvConfig
from formation.geometry import nearest_k, planar_norm, to_body_frame

__all__ = [
    "obstacle_offsets",
    "obstacle_features",
    "neighbour_features",
    "leader_observation",
    "follower_observation",
    "leader_observation_size",
    "follower_observation_size",
    "OBSTACLE_FEATURES",
    "NEIGHBOUR_FEATURES",
]

OBSTACLE_FEATURES = 4
"""Per sensed obstacle: centre (forward, left) / range, surface distance / range, radius / range."""
NEIGHBOUR_FEATURES = 3
"""Per sensed vehicle: relative position (forward, left) / range, distance / range."""


def leader_observation_size(config: EnvConfig) -> int:
    return 3 + OBSTACLE_FEATURES * config.num_sensed_obstacles + int(config.leader_sees_half_width)


def follower_observation_size(config: EnvConfig) -> int:
    return (
        7
        + (2 if config.slot_error_scale > 0 else 0)
        + OBSTACLE_FEATURES * config.num_sensed_obstacles
        + NEIGHBOUR_FEATURES * config.num_sensed_neighbours
    )


def _gather(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """values (*b, n, m, f), index (*b, n, k) -> (*b, n, k, f)."""
    return torch.gather(values, -2, index.unsqueeze(-1).expand(*index.shape, values.shape[-1]))


def obstacle_offsets(
    position: torch.Tensor, obstacles: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Every vehicle's offset to every obstacle centre, and its length.

    Args:
        position: ``(B, n, 2)`` world frame, m.
        obstacles: ``(B, M, 3)`` discs ``(x, y, r)``, m.

    Returns:
        ``(rel, distance)``: ``(B, n, M, 2)`` world frame and ``(B, n, M)``, m. The env computes
        them once per step for both the collision test and the observations.
    """
    rel = obstacles[:, None, :, :2] - position[:, :, None, :]
    return rel, planar_norm(rel)


def obstacle_features(
    position: torch.Tensor,
    heading: torch.Tensor,
    obstacles: torch.Tensor,
    config: EnvConfig,
    offsets: tuple[torch.Tensor, torch.Tensor] | None = None,
) -> torch.Tensor:
    """The nearest ``num_sensed_obstacles`` obstacles within range, nearest surface first.

    Args:
        position: ``(B, n, 2)`` world frame, m.
        heading: ``(B, n)`` rad.
        obstacles: ``(B, M, 3)`` discs ``(x, y, r)``, m.
        offsets: :func:`obstacle_offsets` of these positions, when already computed.

    Returns:
        ``(B, n, K * 4)``; an empty entry ("nothing there") is ``(0, 0, 1, 0)``.
    """
    rng = config.sensing_range
    rel, centre_distance = offsets if offsets is not None else obstacle_offsets(position, obstacles)
    radius = obstacles[:, None, :, 2].expand(rel.shape[:-1])
    surface = centre_distance - radius
    valid = (surface < rng) & (radius > 0)
    index, found = nearest_k(surface, config.num_sensed_obstacles, valid)
    rel_body = to_body_frame(_gather(rel, index), heading.unsqueeze(-1))
    feats = torch.cat(
        (
            rel_body / rng,
            torch.gather(surface, -1, index).unsqueeze(-1) / rng,
            torch.gather(radius, -1, index).unsqueeze(-1) / rng,
        ),
        dim=-1,
    )
    empty = feats.new_tensor([0.0, 0.0, 1.0, 0.0])
    feats = torch.where(found.unsqueeze(-1), feats, empty)
    return feats.flatten(-2)


def neighbour_features(
    position: torch.Tensor, heading: torch.Tensor, config: EnvConfig
) -> torch.Tensor:
    """Every follower's nearest ``num_sensed_neighbours`` other vehicles within range.

    Args:
        position: ``(B, n, 2)`` all vehicles, the leader first, m.
        heading: ``(B, n)`` rad.

    Returns:
        ``(B, n - 1, K * 3)`` for the followers; an empty entry is ``(0, 0, 1)``.
    """
    rng = config.sensing_range
    n = position.shape[-2]
    own = position[:, 1:]  # followers
    rel = position[:, None, :, :] - own[:, :, None, :]  # (B, N, n, 2)
    dist = planar_norm(rel)
    not_self = torch.ones(n - 1, n, dtype=torch.bool, device=position.device)
    not_self[torch.arange(n - 1), torch.arange(1, n)] = False
    index, found = nearest_k(dist, config.num_sensed_neighbours, not_self & (dist < rng))
    rel_body = to_body_frame(_gather(rel, index), heading[:, 1:].unsqueeze(-1))
    feats = torch.cat((rel_body / rng, torch.gather(dist, -1, index).unsqueeze(-1) / rng), dim=-1)
    feats = torch.where(found.unsqueeze(-1), feats, feats.new_tensor([0.0, 0.0, 1.0]))
    return feats.flatten(-2)


def leader_observation(
    position: torch.Tensor,
    heading: torch.Tensor,
    target: torch.Tensor,
    initial_distance: torch.Tensor,
    obstacle_block: torch.Tensor,
    half_width: torch.Tensor | None,
    config: EnvConfig,
) -> torch.Tensor:
    """Leader: distance to target / initial distance, sin and cos of the target's bearing in the
    body frame, the obstacle block (and optionally the formation's half-width / range).

    Args:
        position: ``(B, 1, 2)``; heading: ``(B, 1)``; target: ``(2,)``;
        initial_distance: ``(B, 1)`` m; obstacle_block: ``(B, 1, K*4)``;
        half_width: ``(B, 1)`` m or None.

    Returns:
        ``(B, 1, leader_observation_size(config))``.
    """
    to_target = target - position
    dist = planar_norm(to_target)
    bearing = torch.atan2(to_target[..., 1], to_target[..., 0]) - heading
    parts = [
        (dist / initial_distance).unsqueeze(-1),
        torch.sin(bearing).unsqueeze(-1),
        torch.cos(bearing).unsqueeze(-1),
        obstacle_block,
    ]
    if config.leader_sees_half_width:
        parts.append((half_width / config.sensing_range).unsqueeze(-1))
    return torch.cat(parts, dim=-1)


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
) -> torch.Tensor:
    """Follower: slot error ``p* - p`` in the body frame / d, sin and cos of ``psi_P - psi``,
    ``(v_P - v) / v_max``, ``v / v_max``, the parent's last turn rate / its limit, the obstacle
    block, the neighbour block and, when ``slot_error_scale > 0``, ``tanh(error /
    slot_error_scale)`` in the body frame.

    Args:
        slot_error_world: ``(B, N, 2)`` m; heading, speed, parent_heading, parent_speed,
            parent_turn_fraction: ``(B, N)``; distance: ``(N,)`` m;
        obstacle_block: ``(B, N, K*4)``; neighbour_block: ``(B, N, K'*3)``.

    Returns:
        ``(B, N, follower_observation_size(config))``.
    """
    vmax = config.follower_max_speed
    rel_heading = parent_heading - heading
    err_m = to_body_frame(slot_error_world, heading)
    err_body = err_m / distance.unsqueeze(-1)
    scalars = torch.stack(
        (
            torch.sin(rel_heading),
            torch.cos(rel_heading),
            (parent_speed - speed) / vmax,
            speed / vmax,
            parent_turn_fraction,
        ),
        dim=-1,
    )
    parts = [err_body, scalars, obstacle_block, neighbour_block]
    if config.slot_error_scale > 0:  # last, so that the other features keep their places
        parts.append(torch.tanh(err_m / config.slot_error_scale))
    return torch.cat(parts, dim=-1)
