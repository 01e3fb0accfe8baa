"""The classical controller's followers: virtual-target tracking with feed-forward of the
formation's turn.

Each follower's desired velocity is the velocity of its slot point (its parent's velocity plus
the formation's turn rate times the slot's offset from the parent, rotated by 90 degrees,
capped at :data:`MAX_FEEDFORWARD_SPEED`), plus a correction towards the slot (linear near it,
then along the braking curve of the acceleration limit), plus a repulsion from every vehicle
whose predicted closest approach comes within :data:`NEIGHBOUR_RANGE`. Its direction (never
backwards: a follower ahead of its slot slows down instead) goes through the free-heading
search (:func:`~formation.control.free_heading.free_heading`) against obstacles inflated by the
vehicle radius plus :data:`CLEARANCE`, over :data:`LOOKAHEAD` seconds. The turn rate is
proportional to the heading error (plus the feed-forward), capped for followers with children
(their heading swings move their children's slots); the acceleration is proportional to the
speed error. Everything stays within the env's limits. Units: m, s, rad; world frame.
"""

from __future__ import annotations

import torch

from formation.config import EnvConfig, Vehicles
from formation.control.free_heading import free_heading, heading_fan
from formation.sim.dynamics import wrap_angle
from formation.tree import Formation, subtree_radius

__all__ = ["FollowerLaw", "subtree_turn_caps"]

POSITION_GAIN = 0.5
"""The correction towards the slot is ``this * (slot - p)`` near it, 1/s."""
BRAKING_FRACTION = 0.5
"""The correction is at most ``sqrt(2 * this * follower_max_accel * |slot - p|)``."""
MAX_CORRECTION = 8.0
"""The correction is at most this, m/s."""
MIN_ALONG_SPEED = 3.0
"""The desired heading is computed with at least this speed along the slot's motion, m/s: a
follower ahead of its slot never aims backwards."""
MAX_FEEDFORWARD_SPEED = 2.5
"""The rotation's part of the slot velocity is at most this, m/s."""
HEADING_GAIN = 1.5
"""Turn rate per rad of heading error, 1/s (``this * dt <= 1``)."""
PARENT_TURN_SPEED = 20.0
"""A follower with children turns at most this over the largest nominal distance to one of its
descendants, m/s, except while it avoids an obstacle."""
SPEED_GAIN = 1.0
"""Acceleration per m/s of speed error, 1/s."""
NEIGHBOUR_RANGE = 8.0
"""Repulsion from the vehicles predicted closer than this, m."""
NEIGHBOUR_GAIN = 6.0
"""Repulsion at a predicted contact, m/s."""
NEIGHBOUR_HORIZON = 2.0
"""Prediction horizon of the closest approach, s."""
CLEARANCE = 5.0
"""Kept from obstacle surfaces and the map's edge beyond the vehicle radius, m."""
LOOKAHEAD = 5.0
"""Straight segment checked, in seconds at the current speed."""
ARC_SAMPLES = 4
"""Chords per candidate turn."""
ARC_FRACTION = 0.7
"""The candidate turns use this share of the turn-rate limit."""
FAN_STEP = 15.0
"""Spacing of the fan of candidate headings, degrees."""


def subtree_turn_caps(formation: Formation, vehicles: Vehicles) -> torch.Tensor:
    """``(N,)`` every follower's turn-rate cap, rad/s: :data:`PARENT_TURN_SPEED` over the
    largest nominal distance from it to one of its descendants, at most
    ``follower_max_turn_rate`` (the env's limit for a leaf)."""
    offsets, parent = formation.nominal_offsets()[None], formation.parent_index[None]
    radius = subtree_radius(offsets, parent, formation.depth)[0]
    cap = PARENT_TURN_SPEED / radius[1:].clamp_min(1e-6)
    return cap.clamp(max=vehicles.follower_max_turn_rate)


class FollowerLaw(torch.nn.Module):
    """Every follower's turn rate and acceleration (the module docstring describes the law).

    Args:
        formation: the formation (each follower's parent, its subtree's radius).
        config: the env's config (limits, map).

    Attributes:
        parent_index: ``(N,)`` buffer, each follower's parent, vehicle index (0: the leader).
        turn_cap: ``(N,)`` buffer, :func:`subtree_turn_caps`, rad/s.
    """

    def __init__(self, formation: Formation, config: EnvConfig) -> None:
        super().__init__()
        self.config = config
        self.register_buffer("parent_index", formation.parent_index.clone())
        self.register_buffer("turn_cap", subtree_turn_caps(formation, config.vehicles))
        self.register_buffer("fan", heading_fan(FAN_STEP))

    def controls(
        self,
        position: torch.Tensor,
        heading: torch.Tensor,
        speed: torch.Tensor,
        slot: torch.Tensor,
        formation_turn: torch.Tensor,
        obstacles: torch.Tensor,
        parents: torch.Tensor | None = None,
        failed: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every follower's turn rate and acceleration.

        Args:
            position: ``(B, n, 2)`` all vehicles, the leader first, world frame, m.
            heading: ``(B, n)`` rad; speed: ``(B, n)`` m/s.
            slot: ``(B, N, 2)`` the followers' desired positions, world frame, m.
            formation_turn: ``(B, 1)`` or ``(B, N)`` the turn rate that rotates each slot about
                its parent, rad/s.
            obstacles: ``(B, M, 3)`` discs ``(x, y, r)``, m.
            parents: ``(B, N)`` each follower's parent now, vehicle index (default: the
                formation's, :attr:`parent_index`; after failures, the env's
                ``episode_parents()``).
            failed: ``(B, n)`` bool, the vehicles that have failed (they stand still).

        Returns:
            ``(omega, accel)``: ``(B, N)`` rad/s and m/s^2, within the env's limits.
        """
        vehicles = self.config.vehicles
        own_pos, own_heading, own_speed = position[:, 1:], heading[:, 1:], speed[:, 1:]
        if parents is None:
            parents = self.parent_index.expand(position.shape[0], -1)
        parent_pos = position.gather(1, parents.unsqueeze(-1).expand(-1, -1, 2))
        parent_heading, parent_speed = heading.gather(1, parents), speed.gather(1, parents)
        # The turn rate, capped so that its rotation moves the slot at most
        # MAX_FEEDFORWARD_SPEED (a chattering turn must not shake the followers).
        offset = slot - parent_pos
        lever = torch.linalg.vector_norm(offset, dim=-1).clamp_min(1.0)
        turn = torch.maximum(
            torch.minimum(formation_turn, MAX_FEEDFORWARD_SPEED / lever),
            -MAX_FEEDFORWARD_SPEED / lever,
        )
        # Slot velocity: the parent's velocity + the turn rate x the slot's offset from it.
        parent_dir = torch.stack((torch.cos(parent_heading), torch.sin(parent_heading)), dim=-1)
        slot_vel = parent_speed.unsqueeze(-1) * parent_dir + turn.unsqueeze(-1) * torch.stack(
            (-offset[..., 1], offset[..., 0]), dim=-1
        )
        error = slot - own_pos
        # Saturated correction: linear near the slot, then the braking curve sqrt(2 a e) (so that
        # the accel-limited speed loop does not overshoot), at most MAX_CORRECTION.
        dist = torch.linalg.vector_norm(error, dim=-1, keepdim=True)
        brake = torch.sqrt(2.0 * BRAKING_FRACTION * vehicles.follower_max_accel * dist)
        size = torch.minimum(POSITION_GAIN * dist, brake).clamp(max=MAX_CORRECTION)
        correction = error * (size / dist.clamp_min(1e-6))
        nominal = slot_vel + correction
        moving = nominal if failed is None else nominal.masked_fill(failed[:, 1:, None], 0.0)
        velocity = nominal + self._neighbour_repulsion(position, heading, speed, moving)
        # Path frame: along the slot's motion (the parent's heading if the slot is ~still).
        slot_speed = torch.linalg.vector_norm(slot_vel, dim=-1, keepdim=True)
        along_dir = torch.where(slot_speed > 0.5, slot_vel / slot_speed.clamp_min(1e-6), parent_dir)
        along = (velocity * along_dir).sum(-1)
        cross = along_dir[..., 0] * velocity[..., 1] - along_dir[..., 1] * velocity[..., 0]
        # Never aim backwards: a follower ahead of its slot slows down instead of turning round.
        desired = torch.atan2(along_dir[..., 1], along_dir[..., 0]) + torch.atan2(
            cross, along.clamp_min(MIN_ALONG_SPEED)
        )
        direction = self._avoidance(own_pos, desired, own_heading, own_speed, obstacles)
        heading_error = wrap_angle(direction - own_heading)
        aligned = torch.cos(heading_error)
        omega = HEADING_GAIN * heading_error
        omega = omega + turn * aligned.clamp_min(0.0)
        # A follower with children turns at most its turn_cap, unless it is avoiding an
        # obstacle: its heading swings move its children's slots.
        avoiding = wrap_angle(direction - desired).abs() > 1e-3
        cap = torch.where(avoiding, vehicles.follower_max_turn_rate, self.turn_cap)
        omega = torch.minimum(torch.maximum(omega, -cap), cap)
        # Desired speed: the desired velocity's size (its backward part dropped), projected on
        # the current heading.
        size = torch.sqrt(along.clamp_min(0.0) ** 2 + cross**2)
        target_speed = (size * aligned).clamp(
            vehicles.follower_min_speed, vehicles.follower_max_speed
        )
        accel = (SPEED_GAIN * (target_speed - own_speed)).clamp(
            -vehicles.follower_max_accel, vehicles.follower_max_accel
        )
        return omega, accel

    def _avoidance(
        self,
        position: torch.Tensor,
        desired: torch.Tensor,
        heading: torch.Tensor,
        speed: torch.Tensor,
        obstacles: torch.Tensor,
    ) -> torch.Tensor:
        """Followers' desired headings ``(B, N)`` filtered by :func:`free_heading`.

        Only the followers that an obstacle or a wall could concern (within the look-ahead plus
        a turning diameter) are searched, as one flat batch; the others keep ``desired``.
        """
        cfg = self.config
        rate = ARC_FRACTION * cfg.vehicles.follower_max_turn_rate
        clearance = cfg.vehicles.vehicle_radius + CLEARANCE
        reach = speed * LOOKAHEAD + clearance
        extent = reach + 2.0 * speed / rate + clearance  # (B, N) m
        gap = torch.cdist(position, obstacles[..., :2]) - obstacles[:, None, :, 2]  # (B, N, M)
        active = (obstacles[..., 2] > 0).unsqueeze(1)
        concerned = ((gap < extent.unsqueeze(-1)) & active).any(-1)
        concerned |= position.abs().amax(-1) + extent > cfg.world.map_half_size - clearance
        b, n = torch.nonzero(concerned, as_tuple=True)
        if b.numel() == 0:
            return desired
        chosen, _, _ = free_heading(
            position[b, n].unsqueeze(1),
            desired[b, n].unsqueeze(1),
            heading[b, n].unsqueeze(1),
            speed[b, n].unsqueeze(1),
            obstacles[b],
            torch.tensor([clearance]),
            reach[b, n].unsqueeze(1),
            turn_rate=torch.tensor([rate]),
            turn_accel=torch.tensor([rate / cfg.world.dt]),
            arc_samples=ARC_SAMPLES,
            fan=self.fan,
            bound=cfg.world.map_half_size,
        )
        return desired.index_put((b, n), chosen.squeeze(1))

    def _neighbour_repulsion(
        self,
        position: torch.Tensor,
        heading: torch.Tensor,
        speed: torch.Tensor,
        nominal: torch.Tensor,
    ) -> torch.Tensor:
        """Followers' repulsion from the other vehicles, ``(B, N, 2)`` m/s, world frame.

        Every pair is extrapolated at constant velocity over :data:`NEIGHBOUR_HORIZON`: the
        leader at its current velocity, the followers at their ``nominal`` (slot-tracking)
        velocities ``(B, N, 2)``, not their current ones, so that the repulsion does not feed
        back on the followers' headings (which would make neighbours chatter). Where the closest
        approach comes nearer than :data:`NEIGHBOUR_RANGE`, the follower is pushed along the
        separation at that closest approach, by ``NEIGHBOUR_GAIN * (1 - d / range)``.
        """
        n = position.shape[-2]
        lead = speed[:, :1, None] * torch.stack(
            (torch.cos(heading[:, :1]), torch.sin(heading[:, :1])), -1
        )
        vel = torch.cat((lead, nominal), dim=1)  # (B, n, 2)
        drift = nominal.unsqueeze(-2) - vel.unsqueeze(-3)  # (B, N, n, 2)
        rel = position[:, 1:].unsqueeze(-2) - position.unsqueeze(-3)  # (B, N, n, 2)
        t = -(rel * drift).sum(-1, keepdim=True) / (drift * drift).sum(-1, keepdim=True).clamp_min(
            1e-6
        )
        sep = rel + drift * t.clamp(0.0, NEIGHBOUR_HORIZON)
        dist = torch.linalg.vector_norm(sep, dim=-1, keepdim=True)
        not_self = torch.ones(n - 1, n, 1, device=position.device, dtype=position.dtype)
        not_self[torch.arange(n - 1), torch.arange(1, n)] = 0.0
        push = ((NEIGHBOUR_RANGE - dist) / NEIGHBOUR_RANGE).clamp_min(0.0) * not_self
        return (NEIGHBOUR_GAIN * push * sep / dist.clamp_min(1e-3)).sum(-2)
