"""The formation of each episode: where the vehicles start and where their slots lie.

The tree's nominal slots are laid out level by level (a Python loop over the tree's depth, all
vehicles and envs at once). With training randomisation (:class:`formation.config.Randomization`)
every episode draws its own slot distances, bearings, starts and the width the leader works
with; evaluations always use the formation as given.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import torch

from formation.config import EnvConfig
from formation.sim.geometry import of_vehicles
from formation.tree import Formation, FormationError

__all__ = [
    "EpisodeFormations",
    "closest_gap",
    "level_offsets",
    "start_positions",
    "draw_formations",
    "slot_positions",
]


def closest_gap(points: torch.Tensor) -> torch.Tensor:
    """The smallest distance between two of the ``(k, n, 2)`` points of each row, ``(k,)``, m."""
    n = points.shape[-2]
    apart = torch.eye(n, device=points.device) * 1e9
    return (torch.cdist(points, points) + apart).amin((-1, -2))


def level_offsets(
    distance: torch.Tensor,
    bearing: torch.Tensor,
    parent_index: torch.Tensor,
    depth: int,
    initial_heading: float,
) -> torch.Tensor:
    """Every vehicle's offset from the leader at the initial heading, world frame, m.

    Args:
        distance, bearing: ``(k, N)`` slot distances (m) and bearings (rad).
        parent_index: ``(N,)`` each follower's parent (0: the leader, j: follower j - 1).
        depth: the tree's depth (levels below the leader).
        initial_heading: every vehicle's heading, rad.

    Returns:
        ``(k, n, 2)``, the leader's row zero.
    """
    angle = initial_heading + bearing
    step = torch.stack((torch.cos(angle), torch.sin(angle)), dim=-1) * distance.unsqueeze(-1)
    offsets = torch.zeros(distance.shape[0], distance.shape[1] + 1, 2, device=distance.device)
    for _ in range(depth):  # level by level, all vehicles at once
        parent_offsets = offsets.index_select(1, parent_index)
        offsets = torch.cat((offsets[:, :1], parent_offsets + step), dim=1)
    return offsets


def _rotation(config: EnvConfig) -> torch.Tensor:
    """Turns the formation's offsets (given for a leader heading north) to the initial heading."""
    turn = config.vehicles.initial_heading - math.pi / 2
    c, s = math.cos(turn), math.sin(turn)
    return torch.tensor([[c, -s], [s, c]])


def _envelope(tree: Formation, nominal: torch.Tensor, config: EnvConfig):
    """Where the vehicles of any version of ``tree`` the config can draw may sit, relative to
    the leader: ``(2 n, 2)`` the nominal offsets ``nominal`` ``(n, 2)`` at the smallest and
    largest scale, and ``(2 n, 1)`` a radius around each that bounds the bearing jitter's
    displacement (the sum of ``d * scale_max * jitter`` along the path to the leader) plus the
    start jitter's (``d * scale_max * start_jitter``), m."""
    rnd = config.randomization
    lo, hi = rnd.formation_scale_min, rnd.formation_scale_max
    arc = torch.zeros(tree.num_vehicles)
    for j in tree._topological_order():  # once, at construction
        parent = int(tree.parent_index[j])
        arc[j + 1] = arc[parent] + tree.distances[j] * hi * rnd.bearing_jitter
    arc[1:] += tree.distances * hi * rnd.start_jitter
    points = torch.cat((nominal * lo, nominal * hi))
    return points, torch.cat((arc, arc)).unsqueeze(-1)


def start_positions(tree: Formation, config: EnvConfig) -> torch.Tensor:
    """Every vehicle's start, ``(n, 2)`` world frame, m: the formation shrunk by
    ``start_scale`` around ``leader_start``, the leader moved inward (large formations only)
    until every vehicle starts ``start_margin`` inside the map and the formation, once spread
    into its slots, fits too (with randomisation: every formation that can be drawn).

    Raises:
        FormationError: the formation does not fit the map.
    """
    w, r = config.world, config.vehicles.vehicle_radius
    rotation = _rotation(config)
    nominal = tree.nominal_offsets() @ rotation.T
    leader = torch.tensor(w.leader_start)
    starts = leader + nominal * w.start_scale
    spread, reach = _envelope(tree, nominal, config)
    shift = torch.zeros(2)
    for points, margin in ((spread * w.start_scale, w.start_margin), (spread, 0.0)):
        bound = w.map_half_size - margin - r
        lo = (points - reach).min(0).values + leader + shift
        hi = (points + reach).max(0).values + leader + shift
        if bool(((hi - lo) > 2 * bound).any()):
            raise FormationError(
                f"the formation spans {float((hi - lo).max()):.1f} m, more than the "
                f"{2 * bound:.1f} m the map allows (world.map_half_size={w.map_half_size})"
            )
        shift = shift + (-bound - lo).clamp_min(0) - (hi - bound).clamp_min(0)
    return starts + shift


class EpisodeFormations(NamedTuple):
    """The formation drawn for each of ``k`` episodes."""

    slot_distance: torch.Tensor
    """``(k, N)`` m."""
    slot_bearing: torch.Tensor
    """``(k, N)`` rad."""
    half_width: torch.Tensor
    """``(k,)`` the half-width the leader works with, m."""
    radius: torch.Tensor
    """``(k,)`` the radius the leader works with (its farthest slot), m."""
    starts: torch.Tensor
    """``(k, n, 2)`` world frame, m."""


def draw_formations(
    k: int,
    tree: Formation,
    leader_start: torch.Tensor,
    config: EnvConfig,
    generator: torch.Generator,
) -> EpisodeFormations:
    """Draws ``k`` randomised versions of ``tree`` (:class:`~formation.config.Randomization`).

    Args:
        k: number of episodes.
        tree: the formation; its tensors on the generator's device.
        leader_start: ``(2,)`` the leader's start, m.
        config: the env's config.
        generator: the env's generator (the only source of randomness).
    """
    rnd, dev = config.randomization, leader_start.device
    parent_index = tree.parent_index.to(dev)
    scale = rnd.formation_scale_min + (rnd.formation_scale_max - rnd.formation_scale_min) * (
        torch.rand(k, 1, generator=generator, device=dev)
    )
    n_f = tree.num_followers
    jitter = (torch.rand(k, n_f, generator=generator, device=dev) * 2 - 1) * rnd.bearing_jitter
    distance = tree.distances.to(dev) * scale  # (k, N)
    bearing = tree.bearings.to(dev)
    heading = config.vehicles.initial_heading
    offsets = level_offsets(distance, bearing + jitter, parent_index, tree.depth, heading)
    crowded = closest_gap(offsets) < tree.min_separation
    if bool(crowded.any()):  # those envs keep the bearings as given (scaling keeps gaps)
        jitter = torch.where(crowded.unsqueeze(-1), 0.0, jitter)
        offsets = level_offsets(distance, bearing + jitter, parent_index, tree.depth, heading)
    turn = heading - math.pi / 2
    lateral = offsets[..., 0] * math.cos(turn) + offsets[..., 1] * math.sin(turn)
    widen = 1.0
    if rnd.leader_width_scale_max != 1.0:  # what the leader works with, not the slots
        u = torch.rand(k, generator=generator, device=dev)
        widen = 1.0 + (rnd.leader_width_scale_max - 1.0) * u
    half_width = lateral.abs().amax(-1) * widen
    radius = torch.linalg.vector_norm(offsets, dim=-1).amax(-1) * widen
    starts = leader_start + offsets * config.world.start_scale
    starts = _jittered_starts(starts, distance, rnd.start_jitter, tree.min_separation, generator)
    return EpisodeFormations(distance, bearing + jitter, half_width, radius, starts)


def _jittered_starts(
    starts: torch.Tensor,
    distance: torch.Tensor,
    start_jitter: float,
    min_separation: float,
    generator: torch.Generator,
) -> torch.Tensor:
    """``starts`` ``(k, n, 2)`` (m) with each follower moved by a uniform draw from a disc of
    radius ``start_jitter * distance`` (``(k, N)``, m); an env whose moved vehicles would come
    closer than ``min(min_separation, their closest gap unmoved)`` keeps ``starts``."""
    if start_jitter == 0:
        return starts
    dev = starts.device
    shape = (starts.shape[0], starts.shape[1] - 1)
    radius = start_jitter * distance * torch.rand(shape, generator=generator, device=dev).sqrt()
    angle = 2 * math.pi * torch.rand(shape, generator=generator, device=dev)
    shift = torch.stack((torch.cos(angle), torch.sin(angle)), dim=-1) * radius.unsqueeze(-1)
    moved = torch.cat((starts[:, :1], starts[:, 1:] + shift), dim=1)
    floor = closest_gap(starts).clamp_max(min_separation)
    crowded = closest_gap(moved) < floor
    return torch.where(crowded.view(-1, 1, 1), starts, moved)


def slot_positions(
    position: torch.Tensor,
    heading: torch.Tensor,
    parent_index: torch.Tensor,
    distance: torch.Tensor,
    bearing: torch.Tensor,
) -> torch.Tensor:
    """The followers' slots ``p*_j = p_P + d_j (cos(psi_P + beta_j), sin(psi_P + beta_j))``,
    ``(b, N, 2)`` world frame, m.

    Args:
        position: ``(b, n, 2)`` m; heading: ``(b, n)`` rad; every vehicle, the leader first.
        parent_index: ``(N,)`` each follower's parent (vehicle index), or ``(b, N)`` per env.
        distance, bearing: ``(b, N)`` the slots' distances (m) and bearings (rad).
    """
    angle = of_vehicles(heading, parent_index) + bearing
    offset = torch.stack((torch.cos(angle), torch.sin(angle)), dim=-1)
    return of_vehicles(position, parent_index) + distance.unsqueeze(-1) * offset
