"""Collision checks at the next state and along the route (docs/task.md, *Collisions*).

A vehicle collides with a disc when its own disc overlaps the obstacle at the next state
(``OBSTACLE``) or when the straight chord of its step passes within ``r + radius`` of the
disc's centre (``ROUTE``); two vehicles collide when their closest approach over the step,
both moving linearly, is below ``2 r`` (``VEHICLE``); a vehicle whose disc leaves the map is
``OUT_OF_MAP``. All vehicles, pairs and envs are checked at once; large formations pair only
the vehicles near each other (:mod:`formation.sim.neighbours`), with the same events.
"""

from __future__ import annotations

import functools
from typing import NamedTuple

import torch

from formation.config import EnvConfig
from formation.sim.events import Event
from formation.sim.geometry import (
    closest_approach_distance_sq,
    planar_norm,
    segment_point_distance_sq,
)
from formation.sim.neighbours import use_grid, vehicle_hits
from formation.sim.sensing import Senses, obstacle_offsets, pairwise_offsets

__all__ = [
    "step_events",
    "VehiclePairs",
    "vehicle_pairs",
    "disc_contact",
    "touches_discs",
    "collision_codes",
    "episode_events",
]


class VehiclePairs(NamedTuple):
    """The vehicle pairs ``i < j`` of an ``n``-vehicle formation: ``i``, ``j``, ``flat``
    (``i * n + j``) ``(P,)`` and ``members`` ``(P, n)`` (1 where the pair holds the vehicle)."""

    i: torch.Tensor
    j: torch.Tensor
    flat: torch.Tensor
    members: torch.Tensor


@functools.lru_cache(maxsize=16)
def vehicle_pairs(n: int, device: torch.device) -> VehiclePairs:
    """The :class:`VehiclePairs` of ``n`` vehicles on ``device``, built once per size; only
    the all-pairs path needs them (formations that use the grid,
    :func:`~formation.sim.neighbours.use_grid`, never build them)."""
    i, j = torch.triu_indices(n, n, 1, device=device)
    members = torch.zeros(i.numel(), n, device=device)
    pairs = torch.arange(i.numel(), device=device)
    members[pairs, i] = 1.0
    members[pairs, j] = 1.0
    return VehiclePairs(i, j, i * n + j, members)


def disc_contact(
    old_pos: torch.Tensor,
    pos: torch.Tensor,
    discs: torch.Tensor,
    surface: torch.Tensor,
    vehicle_radius: float,
) -> tuple[torch.Tensor, torch.Tensor]:
    """Which vehicles touch one of ``discs`` ``(B, m, 3)``.

    Args:
        old_pos, pos: ``(B, n, 2)`` positions before and after the step, world frame, m.
        discs: ``(B, m, 3)`` ``(x, y, r)``, m.
        surface: ``(B, n)`` each new position's distance to the nearest of their surfaces, m.
        vehicle_radius: m.

    Returns:
        ``(at_next, along)``: ``(B, n)`` bool each, at the next state and along the route.
    """
    reach = (discs[..., 2] + vehicle_radius).unsqueeze(1)  # (B, 1, m)
    along = (segment_point_distance_sq(old_pos, pos, discs[..., :2]) < reach * reach).any(-1)
    return surface < vehicle_radius, along


def touches_discs(
    old_pos: torch.Tensor, pos: torch.Tensor, discs: torch.Tensor, vehicle_radius: float
) -> torch.Tensor:
    """``(B, n)`` bool: which vehicles touch one of ``discs`` ``(B, m, 3)`` at the next state
    ``pos`` or along the route from ``old_pos`` (``(B, n, 2)`` each, m)."""
    surface = (obstacle_offsets(pos, discs).distance - discs[:, None, :, 2]).amin(-1)
    at_next, along = disc_contact(old_pos, pos, discs, surface, vehicle_radius)
    return at_next | along


def collision_codes(
    old_pos: torch.Tensor,
    pos: torch.Tensor,
    discs: torch.Tensor,
    surface: torch.Tensor,
    pairwise: tuple[torch.Tensor, torch.Tensor] | None,
    vehicle_radius: float,
    map_half_size: float,
) -> torch.Tensor:
    """Each vehicle's own collision code at this step, ``(B, n)`` int64 (0: none); where
    several apply, the highest priority wins (``OBSTACLE`` > ``ROUTE`` > ``VEHICLE`` >
    ``OUT_OF_MAP``).

    Args:
        old_pos, pos: ``(B, n, 2)`` positions before and after the step, m.
        discs: ``(B, m, 3)`` the discs that end an episode.
        surface: ``(B, n)`` from each new position to the nearest surface of ``discs``, m.
        pairwise: :func:`~formation.sim.sensing.pairwise_offsets` of ``pos`` (None: computed
            here if needed; formations that use the grid,
            :func:`~formation.sim.neighbours.vehicle_hits`, do without).
        vehicle_radius, map_half_size: m.
    """
    r = vehicle_radius
    at_next, along = disc_contact(old_pos, pos, discs, surface, r)
    hit_vehicle = vehicle_hits(old_pos, pos, r) if use_grid(pos.shape[-2]) else None
    if hit_vehicle is None:  # every pair
        px, py = pairwise if pairwise is not None else pairwise_offsets(pos)
        pairs = vehicle_pairs(pos.shape[-2], pos.device)
        i, j, flat = pairs.i, pairs.j, pairs.flat
        x0, y0 = old_pos[..., 0], old_pos[..., 1]
        gap_sq = closest_approach_distance_sq(  # (B, pairs)
            x0.index_select(1, i) - x0.index_select(1, j),
            y0.index_select(1, i) - y0.index_select(1, j),
            px.flatten(1).index_select(1, flat),
            py.flatten(1).index_select(1, flat),
        )
        hit_pair = (gap_sq < 4 * r * r).to(pos.dtype)
        hit_vehicle = (hit_pair @ pairs.members) > 0
    outside = (pos.abs() > map_half_size - r).any(-1)
    code = torch.zeros(at_next.shape, dtype=torch.int64, device=pos.device)
    for event, hit in (
        (Event.OUT_OF_MAP, outside),
        (Event.VEHICLE, hit_vehicle),
        (Event.ROUTE, along),
        (Event.OBSTACLE, at_next),
    ):  # the last write wins: highest priority last
        code = torch.where(hit, int(event), code)
    return code


def episode_events(
    vehicle_event: torch.Tensor, reached: torch.Tensor, step_count: torch.Tensor, max_steps: int
) -> torch.Tensor:
    """What ends each env's episode at this step, ``(B,)`` int64: the highest-priority collision
    of any vehicle, else ``GOAL`` when the leader reached the target, else ``TIME_LIMIT`` at
    ``max_steps``, else ``NONE``.

    Args:
        vehicle_event: ``(B, n)`` each vehicle's code (:func:`collision_codes`, the leader's
            ``GOAL`` included); reached: ``(B,)`` bool; step_count: ``(B,)`` steps taken.
    """
    collided = (vehicle_event > 0) & (vehicle_event != Event.GOAL)
    any_collision = collided.any(-1)
    # the highest-priority (lowest) collision code of each env; a float reduction is faster
    worst = torch.where(collided, vehicle_event, 99).to(torch.float32).amin(-1).long()
    root_event = torch.where(any_collision, worst, torch.zeros_like(worst))
    root_event = torch.where(~any_collision & reached, Event.GOAL, root_event)
    timeout = (step_count >= max_steps) & (root_event == Event.NONE)
    root_event = torch.where(timeout, Event.TIME_LIMIT, root_event)
    return root_event


def step_events(
    config: EnvConfig,
    moves: tuple[torch.Tensor, torch.Tensor],
    obstacles: torch.Tensor,
    senses: Senses,
    target: torch.Tensor,
    step_count: torch.Tensor,
    follower_only: tuple[int, torch.Tensor],
) -> tuple[torch.Tensor, ...]:
    """What a step of the env did: every vehicle's event ``(B, n)``, each env's ``(B,)``, whether
    the leader reached the target ``(B,)``, which vehicles pay the collision penalty ``(B, n)``
    and which followers touch a follower-only disc now ``(B, N)``.

    Args:
        config: the env's config.
        moves: every vehicle's position before and after the step, ``(B, n, 2)`` each, m.
        obstacles: ``(B, M, 3)`` discs ``(x, y, r)``, m; with ``k`` follower-only discs, the
            last ``k``.
        senses: what the vehicles sense after the step.
        target: ``(2,)`` m; step_count: ``(B,)`` steps taken, this one included.
        follower_only: ``k`` and which followers touched one of those discs before ``(B, N)``
            (entering one pays once; those discs end nothing).
    """
    (old_pos, pos), (k, contact) = moves, follower_only
    discs, surface = obstacles, senses.nearest_surface
    if k:  # the ordinary discs only
        discs = discs[:, :-k]
        surface = (senses.offsets.distance[..., :-k] - discs[:, None, :, 2]).amin(-1)
    r = config.vehicles.vehicle_radius
    vehicle_event = collision_codes(
        old_pos, pos, discs, surface, senses.pairwise, r, config.world.map_half_size
    )
    collided = vehicle_event > 0
    to_target = target - pos[:, 0]
    reached = (planar_norm(to_target) <= config.world.target_radius) & ~collided[:, 0]
    vehicle_event[:, 0] = torch.where(reached, Event.GOAL, vehicle_event[:, 0])
    root_event = episode_events(vehicle_event, reached, step_count, config.world.max_steps)
    penalised = collided
    if k:
        now = touches_discs(old_pos[:, 1:], pos[:, 1:], obstacles[:, -k:], r)
        penalised = torch.cat((collided[:, :1], collided[:, 1:] | (now & ~contact)), dim=1)
        contact = now
    return vehicle_event, root_event, reached, penalised, contact
