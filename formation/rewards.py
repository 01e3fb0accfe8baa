"""Named reward terms (SPEC.md §7) as pure functions.

The env sums the terms into each group's reward and also returns every term, so that each one
can be logged and evaluated separately.
"""

from __future__ import annotations

import torch

from formation.config import EnvConfig

__all__ = ["LEADER_TERMS", "FOLLOWER_TERMS", "leader_terms", "follower_terms"]

LEADER_TERMS = (
    "progress",
    "goal",
    "collision",
    "steering",
    "clearance",
    "turn",
    "turn_change",
    "formation",
)
FOLLOWER_TERMS = ("formation", "heading", "in_slot", "collision", "clearance", "turn_change")


def leader_terms(
    distance_before: torch.Tensor,
    distance_after: torch.Tensor,
    reached: torch.Tensor,
    collided: torch.Tensor,
    turn_fraction: torch.Tensor,
    clearance_fraction: torch.Tensor,
    turn_speed_fraction: torch.Tensor,
    config: EnvConfig,
    turn_change_fraction: torch.Tensor | None = None,
    turn_change_gate: torch.Tensor | None = None,
    formation_mean: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Leader terms, each of the inputs' shape.

    Args:
        distance_before, distance_after: distance to the target at t and t+1, m.
        reached: bool, the leader reached the target at t+1.
        collided: bool, the leader's own collision (obstacle, route, vehicle, out of map).
        turn_fraction: the leader's turn rate / its limit, in [-1, 1].
        clearance_fraction: the leader's distance to the nearest obstacle surface / the
            clearance its formation needs (half-width + vehicle radius + margin).
        turn_speed_fraction: ``|omega| * R / (follower_max_speed - leader_speed)``, the speed the
            leader's turn asks of the farthest slot (R m away) over the followers' spare speed.
        turn_change_fraction: ``(omega_t - omega_{t-1}) / (2 leader_max_turn_rate)``, in
            [-1, 1] (None: 0).
        turn_change_gate: multiplies the ``turn_change`` term, in [0, 1] (None: 1).
        formation_mean: the mean of the leader's followers' ``formation`` terms, <= 0 (None:
            0).

    Returns:
        ``progress`` = (d_t - d_{t+1}) / (v dt) in [-1, 1]; ``goal`` = +goal_reward on arrival;
        ``collision`` = -collision_penalty on a collision; ``steering`` =
        -leader_steering_weight * turn_fraction^2, gentle turns that followers can track (0 by
        default: not in SPEC.md §7); ``clearance`` = -leader_clearance_weight * clamp(1 -
        clearance_fraction, 0, 1), room for the outer followers (0 by default); ``turn`` =
        -leader_turn_weight * max(turn_speed_fraction - 1, 0)^2, turns the followers can follow
        (0 by default); ``turn_change`` = -leader_turn_change_weight * turn_change_fraction^2,
        no steering back and forth from step to step (0 by default), times
        ``turn_change_gate``; ``formation`` = leader_formation_weight * formation_mean, the
        slot error its path causes (0 by default).
    """
    if turn_change_fraction is None:
        turn_change_fraction = torch.zeros_like(turn_fraction)
    turn_change = -config.leader_turn_change_weight * turn_change_fraction.square()
    if turn_change_gate is not None:
        turn_change = turn_change * turn_change_gate
    step = config.leader_speed * config.dt
    return {
        "progress": ((distance_before - distance_after) / step).clamp(-1.0, 1.0),
        "goal": reached.to(distance_after.dtype) * config.goal_reward,
        "collision": collided.to(distance_after.dtype) * -config.collision_penalty,
        "steering": -config.leader_steering_weight * turn_fraction.square(),
        "clearance": -config.leader_clearance_weight * (1.0 - clearance_fraction).clamp(0.0, 1.0),
        "turn": -config.leader_turn_weight * (turn_speed_fraction - 1.0).clamp_min(0.0).square(),
        "turn_change": turn_change,
        "formation": (
            torch.zeros_like(turn_fraction)
            if formation_mean is None
            else config.leader_formation_weight * formation_mean
        ),
    }


def follower_terms(
    slot_error: torch.Tensor,
    distance: torch.Tensor,
    heading_error: torch.Tensor,
    collided: torch.Tensor,
    config: EnvConfig,
    obstacle_gap: torch.Tensor | None = None,
    turn_change_fraction: torch.Tensor | None = None,
) -> dict[str, torch.Tensor]:
    """Follower terms, each of ``slot_error``'s shape.

    Args:
        slot_error: ``|p* - p|``, m.
        distance: the slot distance d_j, m (broadcastable).
        heading_error: ``psi_P - psi``, rad.
        collided: bool, the follower's own collision.
        obstacle_gap: the gap between the follower's disc and the nearest obstacle surface,
            m (None, as the env passes when the term's weight is 0: a zero ``clearance``).
        turn_change_fraction: ``(omega_t - omega_{t-1}) / (2 follower_max_turn_rate)``, in
            [-1, 1] (None, as the env passes when the term's weight is 0: a zero
            ``turn_change``).

    Returns:
        ``formation`` = ``-min(|e| / d, cap)``; ``heading`` = ``-w (1 - cos) / 2``; ``in_slot`` =
        +bonus when ``|e| < in_slot_radius``; ``collision`` = -collision_penalty;
        ``clearance`` = -follower_clearance_weight * clamp(1 - gap / follower_clearance_distance,
        0, 1), room from obstacles before a contact (0 by default: not in SPEC.md §7);
        ``turn_change`` = -follower_turn_change_weight * turn_change_fraction^2, no steering
        back and forth from step to step (0 by default: not in SPEC.md §7).
    """
    dtype = slot_error.dtype
    if obstacle_gap is None:
        clearance = torch.zeros_like(slot_error)
    else:
        room = 1.0 - obstacle_gap / config.follower_clearance_distance
        clearance = -config.follower_clearance_weight * room.clamp(0.0, 1.0)
    if turn_change_fraction is None:
        turn_change = torch.zeros_like(slot_error)
    else:
        turn_change = -config.follower_turn_change_weight * turn_change_fraction.square()
    return {
        "formation": -(slot_error / distance).clamp_max(config.formation_error_cap),
        "heading": -config.heading_weight * 0.5 * (1.0 - torch.cos(heading_error)),
        "in_slot": (slot_error < config.in_slot_radius).to(dtype) * config.in_slot_bonus,
        "collision": collided.to(dtype) * -config.collision_penalty,
        "clearance": clearance,
        "turn_change": turn_change,
    }
