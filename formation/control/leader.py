"""The classical controller's leader: pure pursuit of the target through the free-heading search,
with a formation-aware turn.

Each step the leader looks for the heading nearest the target bearing whose path (its turn,
then a straight segment towards the target of at most :data:`LOOKAHEAD` m) stays clear of every
obstacle disc inflated by a clearance, and of the map's edge (:func:`free_heading`). The
clearance first tried is the formation's half-width plus the vehicle radius plus
:data:`CLEARANCE_MARGIN`, so that the outer followers pass the disc too; where no path is free
at that clearance (a narrow gap, a wide formation) the search falls back to smaller ones, down
to the vehicle radius plus :data:`MIN_CLEARANCE_MARGIN`, and the followers' own avoidance does
the rest.

The turn is formation-aware: a rigid formation turning at ``omega`` asks a vehicle ``r`` m from
the leader for a speed of about ``v_leader + omega * r`` and an acceleration of ``r *
d(omega)/dt``, so the leader's turn rate and turn acceleration are capped to what the followers
can give (:func:`formation_turn_limit`, :func:`formation_turn_accel`). Where only the env's full
turn rate leaves a free path, and within :data:`FINAL_APPROACH` m of the target, the leader
uses it. Units: m, s, rad; world frame.
"""

from __future__ import annotations

import torch

from formation.config import EnvConfig, Vehicles, World
from formation.control.free_heading import free_heading, heading_fan
from formation.sim.dynamics import leader_turn_range, wrap_angle
from formation.tree import Formation

__all__ = ["LeaderLaw", "clearance_levels", "formation_turn_accel", "formation_turn_limit"]

CLEARANCE_MARGIN = 6.0
"""The first clearance tried: the formation's half-width + vehicle radius + this, m."""
MIN_CLEARANCE_MARGIN = 3.0
"""The smallest clearance tried: vehicle radius + this, m."""
CLEARANCE_LEVELS = (1.0, 0.6, 0.3, 0.0)
"""The clearances tried, as fractions of the way from the smallest to the first, preferred
first."""
LEVEL_COST = 0.3
"""Cost of each step down :data:`CLEARANCE_LEVELS` in the search, rad of heading deviation."""
HEADING_GAIN = 1.0
"""Turn rate per rad of heading error, 1/s."""
TURN_SPEED_FRACTION = 0.8
"""The formation-aware turn rate moves the farthest follower at most this share of the
followers' top speed."""
MIN_TURN_LIMIT = 0.05
"""Floor of the formation-aware turn rate, rad/s."""
TURN_ACCEL_FRACTION = 0.5
"""The formation-aware turn acceleration asks the farthest follower at most this share of the
followers' acceleration limit."""
HARD_TURN_COST = 1.5
"""Cost of the env's full turn rate instead of the formation-aware caps, rad: taken only where
no clearance level has a free path otherwise."""
FINAL_APPROACH = 60.0
"""Within this distance of the target the leader turns at the env's full rate, m."""
LOOKAHEAD = 150.0
"""Longest straight segment checked, m."""
WALL_LOOKAHEAD = 60.0
"""Longest straight segment checked against the map's edge, m."""
WALL_TARGET_MARGIN = 5.0
"""The leader keeps at most ``map_half_size - max|target| - this`` from the map's edge, m."""
ARC_SAMPLES = 8
"""Chords per candidate turn."""
FAN_STEP = 10.0
"""Spacing of the fan of candidate headings, degrees."""


def formation_turn_limit(vehicles: Vehicles, radius: float) -> float:
    """The leader's formation-aware turn-rate cap, rad/s: ``(TURN_SPEED_FRACTION *
    follower_max_speed - leader_speed) / radius`` within ``[MIN_TURN_LIMIT,
    leader_max_turn_rate]``, ``radius`` the largest nominal distance of a follower from the
    leader, m."""
    aware = (TURN_SPEED_FRACTION * vehicles.follower_max_speed - vehicles.leader_speed) / radius
    return float(min(vehicles.leader_max_turn_rate, max(aware, MIN_TURN_LIMIT)))


def formation_turn_accel(vehicles: Vehicles, radius: float) -> float:
    """The leader's formation-aware turn-acceleration cap, rad/s^2: ``TURN_ACCEL_FRACTION *
    follower_max_accel / radius`` (``radius`` as for :func:`formation_turn_limit`, m)."""
    return float(TURN_ACCEL_FRACTION * vehicles.follower_max_accel / radius)


def clearance_levels(formation: Formation, vehicles: Vehicles) -> torch.Tensor:
    """``(L,)`` the clearances from obstacle surfaces that the leader tries, m, preferred first:
    :data:`CLEARANCE_LEVELS` of the way from ``vehicle_radius + MIN_CLEARANCE_MARGIN`` to the
    formation's half-width + ``vehicle_radius + CLEARANCE_MARGIN``."""
    smallest = vehicles.vehicle_radius + MIN_CLEARANCE_MARGIN
    first = formation.half_width() + vehicles.vehicle_radius + CLEARANCE_MARGIN
    levels = torch.tensor([float(f) for f in CLEARANCE_LEVELS])
    return smallest + levels * max(first - smallest, 0)


def wall_clearance(world: World) -> float:
    """The most the leader keeps from the map's edge, m: room to reach the target."""
    return world.map_half_size - max(abs(v) for v in world.target) - WALL_TARGET_MARGIN


class LeaderLaw(torch.nn.Module):
    """The leader's turn rate (the module docstring describes the law).

    Args:
        formation: the formation the leader leads (its radius and half-width set the caps and
            the clearance).
        config: the env's config (limits, map, target).

    Attributes:
        turn_limit: the formation-aware turn-rate cap, rad/s.
        turn_accel: the formation-aware turn-acceleration cap, rad/s^2.
        action_scale: the env's leader turn rate per unit of action, rad/s (for the formation's
            nominal radius).
        inflation: ``(L,)`` buffer, :func:`clearance_levels`, m.
    """

    def __init__(self, formation: Formation, config: EnvConfig) -> None:
        super().__init__()
        self.config = config
        radius = formation.radius()
        self.turn_limit = formation_turn_limit(config.vehicles, radius)
        self.turn_accel = formation_turn_accel(config.vehicles, radius)
        self.action_scale = float(leader_turn_range(config.vehicles, torch.tensor(radius)))
        self.wall_clearance = wall_clearance(config.world)
        self.register_buffer("inflation", clearance_levels(formation, config.vehicles))
        self.register_buffer("fan", heading_fan(FAN_STEP))
        self.register_buffer("target", torch.tensor(config.world.target, dtype=torch.float32))

    def turn_rate(
        self,
        position: torch.Tensor,
        heading: torch.Tensor,
        obstacles: torch.Tensor,
        last_turn_rate: torch.Tensor,
    ) -> torch.Tensor:
        """The leader's turn rate.

        Args:
            position: ``(B, 1, 2)`` world frame, m; heading: ``(B, 1)`` rad; obstacles:
                ``(B, M, 3)`` discs ``(x, y, r)``, m; last_turn_rate: ``(B, 1)`` rad/s.

        Returns:
            ``(B, 1)`` rad/s: within :attr:`turn_limit`, or the env's limit where the search
            needs it or near the target.
        """
        to_target = self.target.to(position) - position
        desired = torch.atan2(to_target[..., 1], to_target[..., 0])
        reach = torch.linalg.vector_norm(to_target, dim=-1).clamp(max=LOOKAHEAD)
        cfg = self.config
        soft = (self.turn_limit, self.turn_accel)
        full = cfg.vehicles.leader_max_turn_rate
        hard = (full, full / cfg.world.dt)
        direction, _, dynamics = free_heading(
            position,
            desired,
            heading,
            torch.full_like(heading, cfg.vehicles.leader_speed),
            obstacles,
            self.inflation,
            reach,
            turn_rate=torch.tensor([soft[0], hard[0]]),
            turn_accel=torch.tensor([soft[1], hard[1]]),
            turn_now=last_turn_rate,
            arc_samples=ARC_SAMPLES,
            fan=self.fan,
            target=self.target,
            bound=cfg.world.map_half_size,
            wall_clearance=self.wall_clearance,
            wall_reach=WALL_LOOKAHEAD,
            level_cost=LEVEL_COST,
            dynamics_cost=HARD_TURN_COST,
        )
        error = wrap_angle(direction - heading)
        # The env's own limits where the search needs them, and within FINAL_APPROACH of the
        # target (the formation no longer matters that close; missing the target does).
        near = torch.linalg.vector_norm(to_target, dim=-1) < FINAL_APPROACH
        use_hard = near | (dynamics == 1)
        limit = torch.where(use_hard, hard[0], soft[0])
        accel = torch.where(use_hard, hard[1], soft[1])
        # Linear near the heading, then the curve that stops the turn in time at the turn
        # acceleration limit, sqrt(2 alpha |e|).
        size = torch.minimum(HEADING_GAIN * error.abs(), torch.sqrt(2.0 * accel * error.abs()))
        omega = torch.sign(error) * torch.minimum(size, limit)
        step = accel * cfg.world.dt
        omega = torch.minimum(torch.maximum(omega, last_turn_rate - step), last_turn_rate + step)
        return torch.minimum(torch.maximum(omega, -limit), limit)
