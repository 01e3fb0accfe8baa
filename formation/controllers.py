"""A classical (non-learned) baseline controller for :class:`formation.env.FormationEnv`.

:class:`ClassicalController` is a batched TorchRL policy (a
:class:`~tensordict.nn.TensorDictModuleBase`): it reads the state keys of a FormationEnv
TensorDict and writes ``("leader", "action")`` and ``("followers", "action")``. Every vehicle of
every environment is computed at once: environments, vehicles, obstacles, candidate headings and
path samples are tensor dimensions; the control computation has no Python loop.

Unlike the learned policies, which only sense the nearest obstacles within ``sensing_range``,
this controller **has a map**: it reads every obstacle disc of every environment from the env
(``env.obstacles``, ``(B, M, 3)``) at every call, so it also sees the layouts that the env draws
on reset. It is also not distributed: each vehicle's law uses its own and its parent's state,
the leader's last turn rate and the neighbours' positions.

Leader (navigation): pure pursuit of the target through a *free-heading* search
(:func:`free_heading`). Each candidate heading (the target bearing, the tangents of every
inflated obstacle disc, a fan around the target bearing) is a path: the turn the leader would
make to reach it, within its turn-rate and turn-acceleration limits, then a straight segment
towards the target (at most ``leader_lookahead`` m). Paths that come closer to an obstacle than
its radius plus a clearance, or too close to the map's edge, are blocked; the leader takes the
free heading closest to the target bearing. The clearance accounts for the formation's
half-width (:meth:`formation.tree.Formation.half_width`), so that the outer followers pass the
obstacle too; where no path is free at that clearance (a narrow gap, a wide formation) the
search falls back to smaller clearances, down to the vehicle radius plus a margin, and the
followers' own avoidance does the rest. The turn is *formation-aware*: a rigid formation turning
at ``omega`` asks a vehicle ``r`` m from the leader for a speed of about ``v_leader + omega *
r`` and an acceleration of ``r * d(omega)/dt``, so the leader's turn rate and turn acceleration
are capped to what the followers can give; where only the env's full turn rate leaves a free
path (and within ``final_approach`` of the target) the leader uses it.

Followers (formation keeping): virtual-target tracking with parent-velocity feed-forward. The
desired velocity is the velocity of the slot point (the parent's velocity, plus the leader's
turn rate times the slot offset rotated by 90 degrees, capped) plus a correction towards the
slot (linear near it, then along the braking curve of the acceleration limit), plus a repulsion
from every vehicle whose predicted closest approach comes within ``neighbour_range``. Its
direction (never backwards: a follower ahead of its slot slows down instead) goes through the
same free-heading search against obstacles inflated by the vehicle radius plus
``follower_clearance``, over ``follower_lookahead`` seconds. The turn rate is proportional to
the heading error (plus the feed-forward), capped for followers with children (their heading
swings move their children's slots); the acceleration is proportional to the speed error.
Everything is clipped to the env's limits before scaling to actions in [-1, 1].
"""

from __future__ import annotations

from collections.abc import Sequence

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from formation.config import EnvConfig
from formation.dynamics import wrap_angle
from formation.tree import Formation, as_formation, subtree_radius

__all__ = ["ClassicalController", "free_heading"]

PARENT_TURN_INDEX = 6
"""Index, in a follower's observation, of its parent's last turn rate / the parent's limit
(:func:`formation.observations.follower_observation`)."""

_BLOCKED_COST = 100.0  # cost of one blocking disc in the free-heading search (rad)


def free_heading(
    position: torch.Tensor,
    desired: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    obstacles: torch.Tensor,
    inflation: torch.Tensor,
    reach: torch.Tensor,
    turn_rate: torch.Tensor,
    turn_accel: torch.Tensor,
    turn_now: torch.Tensor | None = None,
    arc_samples: int = 6,
    aim_margin: float = 2.0,
    turn_weight: float = 0.1,
    fan: torch.Tensor | None = None,
    target: torch.Tensor | None = None,
    target_margin: float = 5.0,
    bound: float | None = None,
    wall_clearance: float | None = None,
    wall_reach: float | None = None,
    level_cost: float = 0.0,
    dynamics_cost: float = 0.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The free heading closest to a desired one, for many vehicles at once.

    Each candidate heading ``theta`` is a path: the turn from ``heading`` to ``theta`` that a
    vehicle with turn-rate limit ``W`` and turn acceleration ``alpha`` makes from its current
    turn rate (rate ramped up at ``alpha``, held at ``W`` at most, ramped down so as to stop at
    ``theta``; sampled at ``arc_samples`` points), then a straight segment of length ``reach``
    along ``theta``. A path is *blocked* by a disc ``(c, r)`` inflated to ``R = r + inflation``
    when it comes closer to ``c`` than ``min(R, d0)``, ``d0`` being the vehicle's distance to
    ``c`` now (so a vehicle already inside ``R`` may still move outward or along), and by the
    map's walls (``|x|, |y| <= bound - margin``, ``margin = min(inflation, wall_clearance)``)
    in the same way. Candidates: ``desired``, both tangents (from the current position) of every
    disc inflated to the first and to the last level plus ``aim_margin`` (perpendicular to the
    centre direction, turned a little outward, from inside), and ``desired + fan``.

    Every combination of a *dynamics* ``d`` (``turn_rate[d]``, ``turn_accel[d]``), a clearance
    *level* ``l`` (``inflation[l]``) and a candidate is scored ``|theta - desired| + turn_weight
    * |theta - heading| + 100 * (number of obstacles and walls blocking it) + level_cost * l +
    dynamics_cost * d`` (angles in rad); the cheapest wins. A vehicle whose desired heading is
    free at the first level with the first dynamics keeps it without the search (it is the
    cheapest then, for ``turn_weight <= 1`` and costs ``>= 0``): the same answer, for less work.

    Args:
        position: ``(B, K, 2)`` world frame, m (``K`` vehicles per env).
        desired: ``(B, K)`` desired heading, world frame, rad.
        heading: ``(B, K)`` current heading, rad.
        speed: ``(B, K)`` m/s, for the arcs.
        obstacles: ``(B, M, 3)`` discs ``(x, y, r)``, m; discs with ``r <= 0`` are inactive.
        inflation: ``(L,)`` clearance levels, m, the preferred first.
        reach: ``(B, K)`` length of the straight segment, m.
        turn_rate: ``(D,)`` turn-rate limits of the dynamics, rad/s, the preferred first.
        turn_accel: ``(D,)`` their turn accelerations, rad/s^2.
        turn_now: ``(B, K)`` the current turn rate, rad/s (default 0).
        arc_samples: chords per arc (0: no arc, straight segments from ``position``).
        aim_margin: the tangents aim at the inflated disc grown by this, m.
        turn_weight: weight of the turn away from the current heading in the cost.
        fan: ``(F,)`` extra candidate offsets from ``desired``, rad (default: every 10 degrees).
        target: ``(2,)`` optional point that no inflated disc may enclose: a disc's inflated
            radius is capped at its centre's distance to ``target`` minus ``target_margin``
            (but never below the bare radius).
        target_margin: m.
        bound: the map's half size, m (``None``: no walls).
        wall_clearance: the walls' margin never exceeds this, m (``None``: the inflation).
        wall_reach: the straight segment's length for the walls, at most, m (``None``: reach).
        level_cost: cost of each step down the clearance levels, rad.
        dynamics_cost: cost of each step down the dynamics, rad.

    Returns:
        ``(heading, level, dynamics)``: ``(B, K)`` the chosen heading (world frame, rad,
        wrapped to (-pi, pi]) and the indices of the chosen level and dynamics (long).
    """
    dev, dt = position.device, position.dtype
    if fan is None:
        fan = torch.deg2rad(torch.arange(-180.0, 180.0, 10.0, device=dev))
    fan = fan.to(position)
    inflation = torch.as_tensor(inflation).to(position).reshape(-1)
    rate = torch.as_tensor(turn_rate).to(position).reshape(-1, 1)  # (D, 1)
    accel = torch.as_tensor(turn_accel).to(position).reshape(-1, 1)
    n_lvl, n_dyn = inflation.shape[0], rate.shape[0]
    centre, radius = obstacles[..., :2], obstacles[..., 2]  # (B, M, 2), (B, M)
    active = radius > 0
    # Inflated radii per level, never enclosing the target: (B, L, M).
    big = radius[:, None, :] + inflation[:, None]
    if target is not None:
        cap = torch.linalg.vector_norm(centre - target.to(centre), dim=-1) - target_margin
        big = torch.minimum(big, torch.maximum(cap, radius)[:, None, :])
    w = centre[:, None, :, :] - position[:, :, None, :]  # (B, K, M, 2)
    dist = torch.linalg.vector_norm(w, dim=-1).clamp_min(1e-6)  # (B, K, M)
    want = desired.unsqueeze(-1)
    paths = dict(
        speed=speed,
        turn_now=turn_now,
        reach=reach,
        arc_samples=arc_samples,
        bound=bound,
        wall_clearance=wall_clearance,
        wall_reach=wall_reach,
    )
    if 0.0 <= turn_weight <= 1.0 and level_cost >= 0.0 and dynamics_cost >= 0.0:
        search = _desired_blocked(
            position, heading, want, centre, big, dist, active, inflation, rate, accel, paths
        )
    else:
        search = torch.ones_like(desired, dtype=torch.bool)
    heading_out = wrap_angle(desired)
    level = torch.zeros_like(desired, dtype=torch.long)
    dynamics = torch.zeros_like(desired, dtype=torch.long)
    if not bool(search.any()):
        return heading_out, level, dynamics
    every = bool(search.all())
    if not every:  # the searched vehicles alone, as a flat batch of one each
        b, k = torch.nonzero(search, as_tuple=True)

        def pick(x: torch.Tensor | None) -> torch.Tensor | None:
            return None if x is None else x[b, k].unsqueeze(1)

        position, heading, want, w, dist = map(pick, (position, heading, want, w, dist))
        paths.update(speed=pick(speed), turn_now=pick(turn_now), reach=pick(reach))
        centre, big, active = centre[b], big[b], active[b]
    # Candidates (B, K, C): desired, tangents of the first and last levels, fan.
    bearing = torch.atan2(w[..., 1], w[..., 0]).unsqueeze(-2)  # (B, K, 1, M)
    levels = [0] if n_lvl == 1 else [0, n_lvl - 1]
    ratio = (big[:, None, levels] + aim_margin) / dist.unsqueeze(-2)  # (B, K, 1|2, M)
    half = torch.asin(ratio.clamp(max=1.0)) + (1.0 - 1.0 / ratio.clamp_min(1.0)).clamp(max=0.5)
    cands = torch.cat(
        ((bearing + half).flatten(-2), (bearing - half).flatten(-2), want, want + fan), dim=-1
    )  # (B, K, C)
    n_blocked, turn = _blocking(
        position, heading, cands, centre, big, dist, active, inflation, rate, accel, **paths
    )
    cost = (
        (wrap_angle(cands - want).abs() + turn_weight * turn.abs())[:, :, None, None, :]
        + n_blocked
        + level_cost * torch.arange(n_lvl, device=dev, dtype=dt)[:, None]
        + dynamics_cost * torch.arange(n_dyn, device=dev, dtype=dt)[:, None, None]
    )  # (B, K, D, L, C)
    best = cost.flatten(-3).argmin(-1)  # (B, K)
    n_c = cands.shape[-1]
    choice = torch.gather(cands, -1, (best % n_c).unsqueeze(-1)).squeeze(-1)
    found = (wrap_angle(choice), (best // n_c) % n_lvl, best // (n_c * n_lvl))
    if every:
        return found
    outs = (heading_out, level, dynamics)
    return tuple(out.index_put((b, k), x.squeeze(1)) for out, x in zip(outs, found, strict=True))


def _desired_blocked(
    position: torch.Tensor,
    heading: torch.Tensor,
    want: torch.Tensor,
    centre: torch.Tensor,
    big: torch.Tensor,
    dist: torch.Tensor,
    active: torch.Tensor,
    inflation: torch.Tensor,
    rate: torch.Tensor,
    accel: torch.Tensor,
    paths: dict,
) -> torch.Tensor:
    """``(B, K)`` True where a disc or a wall blocks the desired heading ``want`` ``(B, K, 1)``
    at the first clearance level with the first dynamics (the arguments as for
    :func:`_blocking`, every level and dynamics given). Where it is free it is
    :func:`free_heading`'s answer: every other candidate costs at least its turn away from it
    (``turn_weight <= 1``), and the other levels and dynamics cost ``>= 0`` more."""
    blocked, _ = _blocking(
        position,
        heading,
        want,
        centre,
        big[:, :1],
        dist,
        active,
        inflation[:1],
        rate[:1],
        accel[:1],
        **paths,
    )
    return blocked[..., 0, 0, 0] > 0


def _blocking(
    position: torch.Tensor,
    heading: torch.Tensor,
    cands: torch.Tensor,
    centre: torch.Tensor,
    big: torch.Tensor,
    dist: torch.Tensor,
    active: torch.Tensor,
    inflation: torch.Tensor,
    rate: torch.Tensor,
    accel: torch.Tensor,
    *,
    speed: torch.Tensor,
    turn_now: torch.Tensor | None,
    reach: torch.Tensor,
    arc_samples: int,
    bound: float | None,
    wall_clearance: float | None,
    wall_reach: float | None,
) -> tuple[torch.Tensor, torch.Tensor]:
    """What blocks each candidate path of :func:`free_heading`, for every dynamics and level.

    Args:
        position: ``(B, K, 2)`` m; heading: ``(B, K)`` rad; cands: ``(B, K, C)`` candidate
            headings, rad; centre: ``(B, M, 2)`` m; big: ``(B, L, M)`` inflated radii, m;
            dist: ``(B, K, M)`` distances to the centres, m; active: ``(B, M)``;
            inflation: ``(L,)`` m; rate, accel: ``(D, 1)`` rad/s, rad/s^2; the rest as for
            :func:`free_heading`.

    Returns:
        ``(cost, turn)``: ``(B, K, D, L, C)`` the blocking cost (``_BLOCKED_COST`` plus the
        depth, m, per blocking disc and per wall; 0: free) and ``(B, K, C)`` each candidate's
        turn from ``heading``, rad.
    """
    n_dyn = rate.shape[0]
    u = torch.stack((torch.cos(cands), torch.sin(cands)), dim=-1)  # (B, K, C, 2)
    turn = wrap_angle(cands - heading.unsqueeze(-1))  # (B, K, C)
    u = u.unsqueeze(2).expand(-1, -1, n_dyn, -1, -1)  # (B, K, D, C, 2)
    length = reach[:, :, None, None, None].expand(*u.shape[:-1], 1)
    if arc_samples > 0:
        points, chord_dir, chord_len = _turn_paths(
            position, heading, speed, turn, turn_now, rate, accel, arc_samples
        )  # (B, K, D, C, S, 2), (B, K, D, C, S, 2), (B, K, D, C, S)
        start = points[..., -1, :]  # (B, K, D, C, 2)
        seg_start = torch.cat(
            (position[:, :, None, None, None, :].expand_as(points[..., :1, :]), points), dim=-2
        )
        seg_dir = torch.cat((chord_dir, u.unsqueeze(-2)), dim=-2)
        seg_len = torch.cat((chord_len, length), dim=-1)
    else:
        points = None
        start = position[:, :, None, None, :].expand_as(u)
        seg_start, seg_dir, seg_len = start.unsqueeze(-2), u.unsqueeze(-2), length
    # Only the discs that some path can reach can block one: keep those (the candidates
    # came from every disc). Exact: a disc farther than the longest path plus its largest
    # inflated radius blocks nothing and costs nothing.
    centre, big, dist, active = _reachable_discs(
        centre, big, dist, active, seg_len.sum(-1).flatten(2).amax(-1)
    )
    # Closest approach of every path to every disc centre, squared: (B, K, D, C, M).
    near = _segment_distance_sq(seg_start, seg_dir, seg_len, centre).amin(-2)
    limit = torch.minimum(big[:, None, None, :, None, :], dist[:, :, None, None, None, :])
    near = near.unsqueeze(3)  # (B, K, D, 1, C, M)
    blocked = (near < limit * limit) & active[:, None, None, None, None, :]
    # Each blocking disc costs _BLOCKED_COST plus how deep (m) the path goes past the limit,
    # so that where every candidate is blocked the shallowest wins.
    depth = (limit - torch.sqrt(near)).clamp_min(0.0)
    n_blocked = torch.where(blocked, _BLOCKED_COST + depth, 0.0).sum(-1)  # (B, K, D, L, C)
    if bound is not None:
        margin = inflation if wall_clearance is None else inflation.clamp(max=wall_clearance)
        wall_len = reach if wall_reach is None else reach.clamp(max=wall_reach)
        far = torch.maximum(
            start.abs().amax(-1), (start + wall_len[:, :, None, None, None] * u).abs().amax(-1)
        )  # (B, K, D, C)
        if points is not None:
            far = torch.maximum(far, points.abs().amax(-1).amax(-1))
        allowed = torch.maximum(
            (bound - margin)[:, None], position.abs().amax(-1)[:, :, None, None, None]
        )  # (B, K, 1, L, 1)
        over = (far.unsqueeze(3) - allowed).clamp_min(0.0)
        n_blocked = n_blocked + torch.where(over > 0, _BLOCKED_COST + over, 0.0)
    return n_blocked, turn


def _turn_paths(
    position: torch.Tensor,
    heading: torch.Tensor,
    speed: torch.Tensor,
    turn: torch.Tensor,
    turn_now: torch.Tensor | None,
    rate: torch.Tensor,
    accel: torch.Tensor,
    samples: int,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
    """The turns by ``turn`` ``(B, K, C)`` rad, for each dynamics ``(D, 1)``, as ``S`` chords:
    their ends ``(B, K, D, C, S, 2)`` (world frame, m; the last one where the turn ends), unit
    directions ``(B, K, D, C, S, 2)`` and lengths ``(B, K, D, C, S)`` (m).

    The turn rate starts at ``turn_now`` (clipped to the limit), ramps at ``accel`` to a peak
    of at most ``rate``, and ramps down to stop at the new heading (when the current rate
    cannot stop in time, it only ramps down: the turn overshoots).
    """
    sign = torch.where(turn < 0, -1.0, 1.0).unsqueeze(2)  # (B, K, 1, C)
    size = turn.abs().unsqueeze(2)
    now = torch.zeros_like(heading) if turn_now is None else turn_now
    w0 = torch.maximum(torch.minimum(sign * now[:, :, None, None], rate), -rate)  # (B, K, D, C)
    over = (w0 > 0) & (w0 * w0 / (2 * accel) >= size)
    peak = torch.minimum(torch.sqrt(accel * size + 0.5 * w0 * w0), rate)
    peak = torch.where(over, w0, peak)
    a1 = torch.where(over, 0.0, (peak * peak - w0 * w0) / (2 * accel))
    t1 = torch.where(over, 0.0, (peak - w0) / accel)
    a3 = peak * peak / (2 * accel)
    a2 = torch.where(over, 0.0, (size - a1 - a3).clamp_min(0.0))
    t2 = a2 / peak.clamp_min(1e-6)
    t3 = peak / accel
    total = t1 + t2 + t3
    k = (torch.arange(samples, device=position.device, dtype=position.dtype) + 0.5) / samples
    t = total.unsqueeze(-1) * k  # (B, K, D, C, S) midpoints of the chords
    t1_, t2_, w0_, peak_ = t1.unsqueeze(-1), t2.unsqueeze(-1), w0.unsqueeze(-1), peak.unsqueeze(-1)
    acc = accel.unsqueeze(-1)
    ramp_up = w0_ * t + 0.5 * acc * t * t
    cruise = a1.unsqueeze(-1) + peak_ * (t - t1_)
    tau = (t - t1_ - t2_).clamp_min(0.0)
    ramp_down = a1.unsqueeze(-1) + a2.unsqueeze(-1) + peak_ * tau - 0.5 * acc * tau * tau
    angle = torch.where(t <= t1_, ramp_up, torch.where(t <= t1_ + t2_, cruise, ramp_down))
    psi = heading[:, :, None, None, None] + sign.unsqueeze(-1) * angle
    step = (speed[:, :, None, None] * total / samples).unsqueeze(-1).expand_as(psi)
    direction = torch.stack((torch.cos(psi), torch.sin(psi)), dim=-1)
    points = position[:, :, None, None, None, :] + torch.cumsum(step.unsqueeze(-1) * direction, -2)
    return points, direction, step


def _reachable_discs(
    centre: torch.Tensor,
    big: torch.Tensor,
    dist: torch.Tensor,
    active: torch.Tensor,
    path_length: torch.Tensor,
    margin: float = 1.0,
) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor]:
    """The discs that a path of at most ``path_length`` could come within their largest
    inflated radius of, in their order, as few columns as the env that needs the most.

    Args:
        centre: ``(B, M, 2)`` m; big: ``(B, L, M)`` inflated radii, m; dist: ``(B, K, M)`` the
            vehicles' distances to the centres, m; active: ``(B, M)`` bool.
        path_length: ``(B, K)`` the longest path of each vehicle, m.
        margin: m of slack on the test (rounding in the squared distances).

    Returns:
        ``centre, big, dist, active`` with ``M`` cut to ``M'`` (the largest count of reachable
        discs over the batch, at least 1); the columns an env does not need are inactive.
    """
    m = centre.shape[1]
    reachable = active & (
        dist - path_length.unsqueeze(-1) < big.amax(1, keepdim=True) + margin
    ).any(1)  # (B, M)
    keep = max(int(reachable.sum(-1).max()), 1)
    if keep >= m:
        return centre, big, dist, active
    index = torch.arange(m, device=centre.device)
    order = torch.where(reachable, index, index + m).argsort(-1)[:, :keep]  # (B, M')
    return (
        centre.gather(1, order.unsqueeze(-1).expand(-1, -1, 2)),
        big.gather(2, order.unsqueeze(1).expand(-1, big.shape[1], -1)),
        dist.gather(2, order.unsqueeze(1).expand(-1, dist.shape[1], -1)),
        reachable.gather(1, order),
    )


def _segment_distance_sq(
    start: torch.Tensor, direction: torch.Tensor, length: torch.Tensor, points: torch.Tensor
) -> torch.Tensor:
    """Squared distance from every point to every segment ``start + s * direction``, ``0 <= s
    <= length``: ``start``, ``direction`` (unit) ``(B, ..., 2)``, ``length`` ``(B, ...)``,
    ``points`` ``(B, M, 2)`` -> ``(B, ..., M)``. Dot products go through batched matmuls."""
    shape = start.shape[:-1]
    b = shape[0]
    s = start.reshape(b, -1, 2)
    u = direction.reshape(b, -1, 2)
    pts_t = points.transpose(1, 2)  # (B, 2, M)
    proj = torch.bmm(u, pts_t) - (s * u).sum(-1, keepdim=True)  # along the segment
    d2 = (
        (points * points).sum(-1).unsqueeze(1)
        - 2.0 * torch.bmm(s, pts_t)
        + (s * s).sum(-1, keepdim=True)
    )
    t = torch.minimum(proj.clamp_min(0.0), length.reshape(b, -1, 1))
    return (d2 - t * (2.0 * proj - t)).clamp_min(0.0).view(*shape, points.shape[1])


class ClassicalController(TensorDictModuleBase):
    """A batched classical leader–follower controller, usable as a TorchRL policy.

    The control laws are described in the module docstring. Every gain is a constructor
    parameter; the defaults are the tuned values. Units: m, s, rad (rad/s, m/s, m/s^2). The
    "Keyword Args" are the leader's gains, the "Other Parameters" the followers'.

    Args:
        env: a :class:`~formation.env.FormationEnv`: its formation, config and target are used,
            and its obstacle map ``env.obstacles`` ``(B, M, 3)`` is read at every call (the
            controller has a map). Alternatively give ``formation``, ``config`` and
            ``obstacles``. The module is moved to the env's device. With an env that draws
            mix formations (``mix=[...]``), each follower's law follows its episode's tree
            (``env.episode_trees()``, read at every call); the leader's limits stay those of
            ``env.formation``.
        formation: the formation, when no ``env`` is given.
        config: the env's :class:`~formation.config.EnvConfig`, when no ``env`` is given
            (default: SPEC.md's values).
        obstacles: when no ``env`` is given: discs ``(x, y, r)`` world frame, m, ``(M, 3)`` or
            ``(B, M, 3)``, or a callable returning them; ``None`` for an empty map.

    Keyword Args:
        clearance: clearance from obstacle surfaces the leader tries first, m. Default
            (``None``): the formation's half-width + vehicle radius + ``clearance_margin``.
        clearance_margin: m (default 6).
        clearance_levels: the clearances tried, as fractions of the way from the minimum
            clearance (vehicle radius + ``min_clearance_margin``) to ``clearance``, preferred
            first (default ``(1.0, 0.6, 0.3, 0.0)``).
        min_clearance_margin: m (default 3).
        level_cost: cost of each step down ``clearance_levels``, rad of heading deviation
            (default 0.3).
        leader_heading_gain: turn rate per rad of heading error, 1/s (default 1.0).
        leader_turn_limit: the formation-aware turn-rate cap, rad/s. Default (``None``):
            ``(turn_speed_fraction * follower_max_speed - leader_speed) / r_max``, ``r_max`` the
            largest nominal distance of a follower from the leader, within
            ``[min_leader_turn_limit, leader_max_turn_rate]``.
        turn_speed_fraction: default 0.8.
        min_leader_turn_limit: rad/s (default 0.05).
        leader_turn_accel: the formation-aware turn-acceleration cap, rad/s^2. Default
            (``None``): ``turn_accel_fraction * follower_max_accel / r_max``.
        turn_accel_fraction: default 0.5.
        hard_turn_cost: cost of using the env's full turn rate instead of the formation-aware
            caps, rad (default 1.5: only when no clearance level has a free path otherwise).
        final_approach: within this distance of the target the leader turns at the env's full
            rate, m (default 60).
        leader_lookahead: longest straight segment checked, m (default 150).
        wall_lookahead: longest straight segment checked against the map's edge, m
            (default 60). The leader keeps ``min(clearance, map_half_size - max|target| - 5)``
            from the edge.
        arc_samples: chords per candidate turn (default 8).
        leader_fan_step: spacing of the fan of candidate headings, degrees (default 10).

    Other Parameters:
        position_gain: correction ``k_p * (slot - p)``, 1/s (default 0.5).
        braking_fraction: the correction is at most ``sqrt(2 * fraction * a_max * |error|)``
            (default 0.5).
        max_correction: the correction is at most this, m/s (default 8).
        min_along_speed: the desired heading is computed with at least this speed along the
            slot's motion, m/s (default 3): a follower ahead of its slot never aims backwards.
        turn_feedforward: whose last turn rate rotates the slot velocity and feeds the turn
            rate: ``"leader"`` (default; the leader's, clipped to ``leader_turn_limit``: the
            formation turning as a rigid body), ``"parent"`` (the parent's own) or ``"none"``.
            Read from the followers' observations (index ``PARENT_TURN_INDEX``).
        max_feedforward_speed: the rotation's part of the slot velocity is at most this, m/s
            (default 2.5).
        heading_gain: turn rate per rad of heading error, 1/s (default 1.5; keep
            ``gain * dt <= 1``).
        parent_turn_speed: a follower with children turns at most this over the largest
            nominal distance to one of its descendants, m/s (default 20), except while avoiding
            an obstacle.
        speed_gain: acceleration per m/s of speed error, 1/s (default 1.0).
        neighbour_range: repulsion from vehicles predicted closer than this, m (default 8).
        neighbour_gain: repulsion at a predicted contact, m/s (default 6).
        neighbour_horizon: prediction horizon of the closest approach, s (default 2).
        follower_clearance: kept from obstacle surfaces and the map's edge beyond the vehicle
            radius, m (default 5).
        follower_lookahead: straight segment checked, in seconds at the current speed
            (default 5).
        follower_arc_samples: chords per candidate turn (default 4).
        follower_arc_fraction: the candidate turns use this fraction of the turn-rate limit
            (default 0.7).
        follower_fan_step: spacing of the fan of candidate headings, degrees (default 15).
        aim_margin: (leader and followers) the tangent candidates aim this far outside the
            inflated discs, m (default 2).
        turn_weight: (leader and followers) cost per rad of turn from the current heading, in
            the search (default 0.1).

    In keys: ``(group, key)`` for group ``"leader"``, ``"followers"`` and key ``"position"``
    ``[B, n, 2]`` (world frame, m), ``"heading"`` ``[B, n, 1]`` (rad), ``"speed"`` ``[B, n, 1]``
    (m/s); ``("followers", "slot")`` ``[B, N, 2]`` (world frame, m); ``("followers",
    "observation")`` (its parent's last turn rate, index ``PARENT_TURN_INDEX``). Out keys:
    ``("leader", "action")`` ``[B, 1, 1]`` = omega / leader_max_turn_rate and ``("followers",
    "action")`` ``[B, N, 2]`` = (omega / follower_max_turn_rate, a / follower_max_accel), all in
    [-1, 1]. The module keeps no state between calls.

    Example:
        >>> from formation.env import FormationEnv
        >>> from formation.events import Event
        >>> env = FormationEnv("paper-3", num_envs=4, obstacles=[(0.0, 0.0, 15.0)], seed=0)
        >>> policy = ClassicalController(env)
        >>> td = env.rollout(200, policy, break_when_any_done=True)
        >>> actions = td["followers", "action"]
        >>> actions.shape[-1], bool(actions.abs().max() <= 1)
        (2, True)
        >>> bool((td["next", "event"][:, -1] == Event.GOAL).all())  # every leader reached it
        True
    """

    def __init__(
        self,
        env=None,
        *,
        formation: Formation | str | None = None,
        config: EnvConfig | None = None,
        obstacles=None,
        clearance: float | None = None,
        clearance_margin: float = 6.0,
        clearance_levels: Sequence[float] = (1.0, 0.6, 0.3, 0.0),
        min_clearance_margin: float = 3.0,
        leader_heading_gain: float = 1.0,
        leader_turn_limit: float | None = None,
        turn_speed_fraction: float = 0.8,
        min_leader_turn_limit: float = 0.05,
        leader_turn_accel: float | None = None,
        turn_accel_fraction: float = 0.5,
        position_gain: float = 0.5,
        max_correction: float = 8.0,
        braking_fraction: float = 0.5,
        min_along_speed: float = 3.0,
        max_feedforward_speed: float = 2.5,
        heading_gain: float = 1.5,
        speed_gain: float = 1.0,
        turn_feedforward: str = "leader",
        neighbour_range: float = 8.0,
        neighbour_gain: float = 6.0,
        neighbour_horizon: float = 2.0,
        follower_clearance: float = 5.0,
        follower_lookahead: float = 5.0,
        aim_margin: float = 2.0,
        level_cost: float = 0.3,
        turn_weight: float = 0.1,
        leader_lookahead: float = 150.0,
        final_approach: float = 60.0,
        wall_lookahead: float = 60.0,
        arc_samples: int = 8,
        follower_arc_samples: int = 4,
        follower_arc_fraction: float = 0.7,
        follower_fan_step: float = 15.0,
        leader_fan_step: float = 10.0,
        hard_turn_cost: float = 1.5,
        parent_turn_speed: float = 20.0,
    ) -> None:
        super().__init__()
        self._episode_trees = None
        if env is not None:
            formation, config = env.formation, env.config
            # Closures, not attributes: the env (an nn.Module) must not become a submodule.
            self._obstacles = lambda: env.obstacles
            if env.mixed:
                self._episode_trees = env.episode_trees
        else:
            if formation is None:
                raise ValueError("ClassicalController needs an env, or a formation")
            self._obstacles = obstacles
        self.formation = as_formation(formation)
        trees = env.trees if env is not None else [self.formation]
        self.config = config if config is not None else EnvConfig()
        cfg = self.config
        self.in_keys = [
            (group, key)
            for group in ("leader", "followers")
            for key in ("position", "heading", "speed")
        ] + [("followers", "slot"), ("followers", "observation")]
        self.out_keys = [("leader", "action"), ("followers", "action")]

        half_width = self.formation.half_width()
        self.min_clearance = cfg.vehicle_radius + min_clearance_margin
        self.clearance = (
            half_width + cfg.vehicle_radius + clearance_margin if clearance is None else clearance
        )
        levels = torch.tensor([float(f) for f in clearance_levels])
        self.register_buffer(
            "inflation", self.min_clearance + levels * max(self.clearance - self.min_clearance, 0)
        )
        if leader_turn_limit is None:
            aware = (
                turn_speed_fraction * cfg.follower_max_speed - cfg.leader_speed
            ) / self.formation.radius()
            leader_turn_limit = min(cfg.leader_max_turn_rate, max(aware, min_leader_turn_limit))
        self.leader_turn_limit = float(leader_turn_limit)
        if leader_turn_accel is None:
            leader_turn_accel = (
                turn_accel_fraction * cfg.follower_max_accel / self.formation.radius()
            )
        self.leader_turn_accel = float(leader_turn_accel)
        # the env's leader turn rate per unit of action (formation-aware when the config says so)
        radius = torch.tensor(self.formation.radius())
        self.leader_action_scale = float(cfg.leader_action_scale(radius))
        self.leader_heading_gain = float(leader_heading_gain)
        self.position_gain = float(position_gain)
        self.max_correction = float(max_correction)
        self.braking_fraction = float(braking_fraction)
        self.min_along_speed = float(min_along_speed)
        self.max_feedforward_speed = float(max_feedforward_speed)
        self.heading_gain = float(heading_gain)
        self.speed_gain = float(speed_gain)
        if turn_feedforward not in ("leader", "parent", "none"):
            raise ValueError(
                f"turn_feedforward must be 'leader', 'parent' or 'none', got {turn_feedforward!r}"
            )
        self.turn_feedforward = turn_feedforward
        self.neighbour_range = float(neighbour_range)
        self.neighbour_gain = float(neighbour_gain)
        self.neighbour_horizon = float(neighbour_horizon)
        self.follower_clearance = float(follower_clearance)
        self.follower_lookahead = float(follower_lookahead)
        self.aim_margin = float(aim_margin)
        self.level_cost = float(level_cost)
        self.turn_weight = float(turn_weight)
        self.leader_lookahead = float(leader_lookahead)
        self.final_approach = float(final_approach)
        self.wall_lookahead = float(wall_lookahead)
        self.arc_samples = int(arc_samples)
        self.follower_arc_samples = int(follower_arc_samples)
        self.follower_arc_fraction = float(follower_arc_fraction)
        self.hard_turn_cost = float(hard_turn_cost)
        self.register_buffer(
            "leader_fan", torch.deg2rad(torch.arange(-180.0, 180.0, float(leader_fan_step)))
        )
        self.register_buffer(
            "follower_fan", torch.deg2rad(torch.arange(-180.0, 180.0, float(follower_fan_step)))
        )
        self.wall_clearance = cfg.map_half_size - max(abs(v) for v in cfg.target) - 5.0
        self.parent_turn_speed = float(parent_turn_speed)
        self.register_buffer("target", torch.tensor(cfg.target, dtype=torch.float32))
        # Per tree (T = 1, or the env's formation then its mix formations), (T, N): each
        # follower's parent and its turn-rate cap.
        self.register_buffer("tree_parent", torch.stack([t.parent_index for t in trees]))
        self.register_buffer(
            "tree_turn_cap", torch.stack([self._subtree_turn_caps(t) for t in trees])
        )
        if env is not None:
            self.to(env.device)

    @property
    def parent_index(self) -> torch.Tensor:
        """``(N,)`` each follower's parent in the formation, vehicle index (0: the leader)."""
        return self.tree_parent[0]

    @property
    def follower_turn_cap(self) -> torch.Tensor:
        """``(N,)`` the formation's followers' turn-rate caps, rad/s."""
        return self.tree_turn_cap[0]

    def _subtree_turn_caps(self, tree: Formation) -> torch.Tensor:
        """``(N,)`` every follower's turn-rate cap in ``tree``, rad/s: ``parent_turn_speed`` over
        the largest nominal distance from it to one of its descendants (the env's limit for a
        leaf)."""
        offsets, parent = tree.nominal_offsets()[None], tree.parent_index[None]
        radius = subtree_radius(offsets, parent, tree.depth)[0]
        cap = self.parent_turn_speed / radius[1:].clamp_min(1e-6)
        return cap.clamp(max=self.config.follower_max_turn_rate)

    # ------------------------------------------------------------------ obstacles
    def obstacles(self, batch: int, like: torch.Tensor) -> torch.Tensor:
        """The obstacle map, ``(B, M, 3)`` discs ``(x, y, r)`` world frame, m."""
        if callable(self._obstacles):
            obs = self._obstacles()
        elif self._obstacles is None:
            obs = like.new_tensor([[1.0e6, 1.0e6, 0.0]])
        else:
            obs = torch.as_tensor(self._obstacles)
        obs = obs.to(like)
        if obs.ndim == 2:
            obs = obs.unsqueeze(0)
        return obs.expand(batch, -1, -1)

    # ------------------------------------------------------------------ control laws
    def leader_turn_rate(
        self,
        position: torch.Tensor,
        heading: torch.Tensor,
        obstacles: torch.Tensor,
        last_turn_rate: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The leader's turn rate, rad/s.

        Args:
            position: ``(B, 1, 2)`` world frame, m; heading: ``(B, 1)`` rad; obstacles:
                ``(B, M, 3)``.

        Returns:
            ``(B, 1)`` rad/s, within ``leader_turn_limit``.
        """
        to_target = self.target.to(position) - position
        desired = torch.atan2(to_target[..., 1], to_target[..., 0])
        reach = torch.linalg.vector_norm(to_target, dim=-1).clamp(max=self.leader_lookahead)
        cfg = self.config
        soft = (self.leader_turn_limit, self.leader_turn_accel)
        hard = (cfg.leader_max_turn_rate, cfg.leader_max_turn_rate / cfg.dt)
        direction, _, dynamics = free_heading(
            position,
            desired,
            heading,
            torch.full_like(heading, cfg.leader_speed),
            obstacles,
            self.inflation,
            reach,
            turn_rate=torch.tensor([soft[0], hard[0]]),
            turn_accel=torch.tensor([soft[1], hard[1]]),
            turn_now=last_turn_rate,
            arc_samples=self.arc_samples,
            aim_margin=self.aim_margin,
            turn_weight=self.turn_weight,
            fan=self.leader_fan,
            target=self.target,
            bound=cfg.map_half_size,
            wall_clearance=self.wall_clearance,
            wall_reach=self.wall_lookahead,
            level_cost=self.level_cost,
            dynamics_cost=self.hard_turn_cost,
        )
        error = wrap_angle(direction - heading)
        # The env's own limits where the search needs them, and within final_approach of the
        # target (the formation no longer matters that close; missing the target does).
        near = torch.linalg.vector_norm(to_target, dim=-1) < self.final_approach
        use_hard = near | (dynamics == 1)
        limit = torch.where(use_hard, hard[0], soft[0])
        accel = torch.where(use_hard, hard[1], soft[1])
        # Linear near the heading, then the curve that stops the turn in time at the turn
        # acceleration limit, sqrt(2 alpha |e|).
        size = torch.minimum(
            self.leader_heading_gain * error.abs(), torch.sqrt(2.0 * accel * error.abs())
        )
        omega = torch.sign(error) * torch.minimum(size, limit)
        if last_turn_rate is not None:
            step = accel * cfg.dt
            omega = torch.minimum(
                torch.maximum(omega, last_turn_rate - step), last_turn_rate + step
            )
            omega = torch.minimum(torch.maximum(omega, -limit), limit)
        return omega

    def follower_controls(
        self,
        position: torch.Tensor,
        heading: torch.Tensor,
        speed: torch.Tensor,
        slot: torch.Tensor,
        parent_turn_rate: torch.Tensor,
        obstacles: torch.Tensor,
        parents: torch.Tensor | None = None,
        turn_cap: torch.Tensor | None = None,
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Every follower's turn rate and acceleration.

        Args:
            position: ``(B, n, 2)`` all vehicles, the leader first, world frame, m.
            heading: ``(B, n)`` rad; speed: ``(B, n)`` m/s.
            slot: ``(B, N, 2)`` the followers' desired positions, world frame, m.
            parent_turn_rate: ``(B, N)`` each follower's parent's turn rate, rad/s.
            obstacles: ``(B, M, 3)``.
            parents: ``(B, N)`` each follower's parent per env, vehicle indices (None: the
                formation's, :attr:`parent_index`).
            turn_cap: ``(B, N)`` the followers' turn-rate caps, rad/s (None: the formation's,
                :attr:`follower_turn_cap`).

        Returns:
            ``(omega, accel)``: ``(B, N)`` rad/s and m/s^2, within the env's limits.
        """
        cfg = self.config
        own_pos, own_heading, own_speed = position[:, 1:], heading[:, 1:], speed[:, 1:]
        if parents is None:
            parents = self.parent_index.expand(position.shape[0], -1)
        parent_pos = position.gather(1, parents.unsqueeze(-1).expand(-1, -1, 2))
        parent_heading, parent_speed = heading.gather(1, parents), speed.gather(1, parents)
        # The parent's turn rate, capped so that its rotation moves the slot at most
        # max_feedforward_speed (a chattering parent must not shake its children).
        offset = slot - parent_pos
        lever = torch.linalg.vector_norm(offset, dim=-1).clamp_min(1.0)
        turn = torch.maximum(
            torch.minimum(parent_turn_rate, self.max_feedforward_speed / lever),
            -self.max_feedforward_speed / lever,
        )
        # Slot velocity: the parent's velocity + its turn rate x the slot's offset from it.
        parent_dir = torch.stack((torch.cos(parent_heading), torch.sin(parent_heading)), dim=-1)
        slot_vel = parent_speed.unsqueeze(-1) * parent_dir + turn.unsqueeze(-1) * torch.stack(
            (-offset[..., 1], offset[..., 0]), dim=-1
        )
        error = slot - own_pos
        # Saturated correction: linear near the slot, then the braking curve sqrt(2 a e) (so that
        # the accel-limited speed loop does not overshoot), at most max_correction.
        dist = torch.linalg.vector_norm(error, dim=-1, keepdim=True)
        brake = torch.sqrt(2.0 * self.braking_fraction * cfg.follower_max_accel * dist)
        size = torch.minimum(self.position_gain * dist, brake).clamp(max=self.max_correction)
        correction = error * (size / dist.clamp_min(1e-6))
        nominal = slot_vel + correction
        velocity = nominal + self._neighbour_repulsion(position, heading, speed, nominal)
        # Path frame: along the slot's motion (the parent's heading if the slot is ~still).
        slot_speed = torch.linalg.vector_norm(slot_vel, dim=-1, keepdim=True)
        along_dir = torch.where(slot_speed > 0.5, slot_vel / slot_speed.clamp_min(1e-6), parent_dir)
        along = (velocity * along_dir).sum(-1)
        cross = along_dir[..., 0] * velocity[..., 1] - along_dir[..., 1] * velocity[..., 0]
        # Never aim backwards: a follower ahead of its slot slows down instead of turning round.
        desired = torch.atan2(along_dir[..., 1], along_dir[..., 0]) + torch.atan2(
            cross, along.clamp_min(self.min_along_speed)
        )
        direction = self._follower_avoidance(own_pos, desired, own_heading, own_speed, obstacles)
        heading_error = wrap_angle(direction - own_heading)
        aligned = torch.cos(heading_error)
        omega = self.heading_gain * heading_error
        omega = omega + turn * aligned.clamp_min(0.0)
        # A follower with children turns at most parent_turn_speed / (its subtree's radius),
        # unless it is avoiding an obstacle: its heading swings move its children's slots.
        avoiding = wrap_angle(direction - desired).abs() > 1e-3
        cap = self.follower_turn_cap if turn_cap is None else turn_cap
        cap = torch.where(avoiding, cfg.follower_max_turn_rate, cap)
        omega = torch.minimum(torch.maximum(omega, -cap), cap)
        # Desired speed: the desired velocity's size (its backward part dropped), projected on
        # the current heading.
        size = torch.sqrt(along.clamp_min(0.0) ** 2 + cross**2)
        target_speed = (size * aligned).clamp(cfg.follower_min_speed, cfg.follower_max_speed)
        accel = (self.speed_gain * (target_speed - own_speed)).clamp(
            -cfg.follower_max_accel, cfg.follower_max_accel
        )
        return omega, accel

    def _follower_avoidance(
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
        rate = self.follower_arc_fraction * cfg.follower_max_turn_rate
        clearance = cfg.vehicle_radius + self.follower_clearance
        reach = speed * self.follower_lookahead + clearance
        extent = reach + 2.0 * speed / rate + clearance  # (B, N) m
        gap = torch.cdist(position, obstacles[..., :2]) - obstacles[:, None, :, 2]  # (B, N, M)
        active = (obstacles[..., 2] > 0).unsqueeze(1)
        concerned = ((gap < extent.unsqueeze(-1)) & active).any(-1)
        concerned |= position.abs().amax(-1) + extent > cfg.map_half_size - clearance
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
            turn_accel=torch.tensor([rate / cfg.dt]),
            arc_samples=self.follower_arc_samples,
            aim_margin=self.aim_margin,
            turn_weight=self.turn_weight,
            fan=self.follower_fan,
            bound=cfg.map_half_size,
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

        Every pair is extrapolated at constant velocity over ``neighbour_horizon``: the leader at
        its current velocity, the followers at their ``nominal`` (slot-tracking) velocities
        ``(B, N, 2)``, not their current ones, so that the repulsion does not feed back on the
        followers' headings (which would make neighbours chatter). Where the closest approach
        comes nearer than ``neighbour_range``, the follower is pushed along the separation at
        that closest approach, by ``neighbour_gain * (1 - d / range)``.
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
        sep = rel + drift * t.clamp(0.0, self.neighbour_horizon)
        dist = torch.linalg.vector_norm(sep, dim=-1, keepdim=True)
        not_self = torch.ones(n - 1, n, 1, device=position.device, dtype=position.dtype)
        not_self[torch.arange(n - 1), torch.arange(1, n)] = 0.0
        push = ((self.neighbour_range - dist) / self.neighbour_range).clamp_min(0.0) * not_self
        return (self.neighbour_gain * push * sep / dist.clamp_min(1e-3)).sum(-2)

    def _state(self, tensordict: TensorDictBase):
        """``(position (B, n, 2), heading (B, n), speed (B, n), obstacles (B, M, 3), parent_turn
        (B, N), last_leader_turn (B, 1), parents (B, N), turn_cap (B, N))`` from an env's output:
        every vehicle, the leader first, world frame, m, rad, m/s, rad/s; ``parents`` (vehicle
        indices) and ``turn_cap`` are each env's episode's tree's."""
        lp = tensordict.get(("leader", "position"))
        fp = tensordict.get(("followers", "position"))
        position = torch.cat((lp, fp), dim=-2)
        heading = torch.cat(
            (tensordict.get(("leader", "heading")), tensordict.get(("followers", "heading"))), -2
        )[..., 0]
        speed = torch.cat(
            (tensordict.get(("leader", "speed")), tensordict.get(("followers", "speed"))), -2
        )[..., 0]
        obstacles = self.obstacles(position.shape[0], position)
        frac = tensordict.get(("followers", "observation"))[..., PARENT_TURN_INDEX]
        if self._episode_trees is None:
            tree = torch.zeros(position.shape[0], dtype=torch.long, device=position.device)
        else:
            tree = self._episode_trees()  # (B,) which tree each env's episode uses
        parents, turn_cap = self.tree_parent[tree], self.tree_turn_cap[tree]  # (B, N)
        cfg = self.config
        by_leader = parents == 0
        limit = torch.where(by_leader, cfg.leader_max_turn_rate, cfg.follower_max_turn_rate)
        parent_turn = frac * limit.to(frac)
        # A follower of the leader: its observation carries the leader's last turn rate.
        last_leader_turn = parent_turn.gather(1, by_leader.int().argmax(-1, keepdim=True))
        return (
            position,
            heading,
            speed,
            obstacles,
            parent_turn,
            last_leader_turn,
            parents,
            turn_cap,
        )

    def follower_actions(
        self, tensordict: TensorDictBase, state=None, envs: torch.Tensor | None = None
    ) -> torch.Tensor:
        """The followers' actions, ``(B, N, 2)`` = (omega / follower_max_turn_rate, a /
        follower_max_accel) in [-1, 1], from an env's output (``state``: its :meth:`_state`, if
        already read; ``envs``: ``(R,)`` indices of the only envs to compute, ``(R, N, 2)``)."""
        cfg = self.config
        state = state if state is not None else self._state(tensordict)
        slot = tensordict.get(("followers", "slot"))
        if envs is not None:
            state = tuple(s[envs] for s in state)
            slot = slot[envs]
        position, heading, speed, obstacles, parent_turn, last_leader_turn, parents, cap = state
        if self.turn_feedforward == "leader":
            lim = self.leader_turn_limit
            parent_turn = last_leader_turn.clamp(-lim, lim).expand_as(parent_turn)
        elif self.turn_feedforward == "none":
            parent_turn = torch.zeros_like(parent_turn)
        omega, accel = self.follower_controls(
            position, heading, speed, slot, parent_turn, obstacles, parents, cap
        )
        return torch.stack(
            (omega / cfg.follower_max_turn_rate, accel / cfg.follower_max_accel), dim=-1
        ).clamp(-1, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = self._state(tensordict)
        position, heading, _, obstacles, _, last_leader_turn, _, _ = state
        omega_l = self.leader_turn_rate(
            position[:, :1], heading[:, :1], obstacles, last_leader_turn
        )
        tensordict.set(
            ("leader", "action"), (omega_l / self.leader_action_scale).clamp(-1, 1).unsqueeze(-1)
        )
        tensordict.set(("followers", "action"), self.follower_actions(tensordict, state))
        return tensordict
