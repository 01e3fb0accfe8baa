"""Batched unicycle kinematics and control limits (docs/task.md, *Vehicles*).

Every function works on tensors of any leading shape; the vehicle axis is just another
dimension, so a formation of 3 and one of 300 run the same code.
"""

from __future__ import annotations

import math

import torch

from formation.config import Vehicles

__all__ = ["wrap_angle", "unicycle_step", "leader_turn_range"]


def wrap_angle(angle: torch.Tensor) -> torch.Tensor:
    """Wraps angles (rad) to the interval (-pi, pi]."""
    return math.pi - torch.remainder(math.pi - angle, 2 * math.pi)


def unicycle_step(
    position: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    turn_rate: torch.Tensor,
    accel: torch.Tensor,
    dt: float,
    v_min: float | torch.Tensor,
    v_max: float | torch.Tensor,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """Advances unicycles by one step of constant turn rate and acceleration.

    The speed is clipped first, ``v' = clip(v + a*dt, v_min, v_max)``, and the vehicle follows
    the exact circular arc of the constant turn rate at the mean speed ``(v + v') / 2``. The
    displacement is the arc's chord, ``vbar*dt*sinc(w*dt/2)`` long, pointing along
    ``heading + w*dt/2``; it has no singularity at ``w = 0``.

    Args:
        position: ``(*batch, 2)`` world frame, m.
        heading: ``(*batch,)`` world frame, rad.
        speed: ``(*batch,)`` m/s.
        turn_rate: ``(*batch,)`` rad/s, constant over the step.
        accel: ``(*batch,)`` m/s^2, constant over the step.
        dt: step length, s.
        v_min: lower speed limit, m/s (a float, or a tensor broadcastable to ``speed``).
        v_max: upper speed limit, m/s.

    Returns:
        ``(position', heading', speed')`` with the shapes of the inputs; ``heading'`` is wrapped
        to (-pi, pi].
    """
    new_speed = torch.clamp(speed + accel * dt, v_min, v_max)
    mean_speed = 0.5 * (speed + new_speed)
    half_turn = 0.5 * turn_rate * dt
    # torch.sinc is the normalised sinc, sin(pi x) / (pi x).
    chord = mean_speed * dt * torch.sinc(half_turn / math.pi)
    direction = heading + half_turn
    step = torch.stack((chord * torch.cos(direction), chord * torch.sin(direction)), dim=-1)
    return position + step, wrap_angle(heading + turn_rate * dt), new_speed


def leader_turn_range(vehicles: Vehicles, radius: torch.Tensor) -> torch.Tensor:
    """The leader's turn rate at action +-1, rad/s, for formations of radius ``radius`` (m, any
    shape): ``leader_max_turn_rate``, or with ``leader_turn_speed_fraction`` > 0
    ``clamp((fraction * follower_max_speed - leader_speed) / radius, leader_min_turn_range,
    leader_max_turn_rate)``, so that turning moves the farthest slot at most at that share of
    the followers' top speed."""
    full = torch.full_like(radius, vehicles.leader_max_turn_rate)
    if vehicles.leader_turn_speed_fraction == 0:
        return full
    spare = (
        vehicles.leader_turn_speed_fraction * vehicles.follower_max_speed - vehicles.leader_speed
    )
    aware = spare / radius.clamp_min(1e-6)
    return aware.clamp(vehicles.leader_min_turn_range, vehicles.leader_max_turn_rate)
