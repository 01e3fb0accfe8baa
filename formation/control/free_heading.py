"""The free-heading search: the heading nearest a desired one whose path stays clear of every
obstacle disc and of the map's edge, for many vehicles at once.

:func:`free_heading` scores candidate headings (the desired one, the tangents of every inflated
disc, a fan around the desired one), each a path (a turn within the vehicle's turn-rate and
turn-acceleration limits, then a straight segment), at several clearance levels and turn
dynamics at once; :class:`~formation.control.classical.ClassicalController`'s leader and
followers both steer through it. Environments, vehicles, discs, candidates and path samples
are tensor dimensions; nothing loops in Python.
"""

from __future__ import annotations

import torch

from formation.sim.dynamics import wrap_angle

__all__ = ["free_heading", "heading_fan"]

_BLOCKED_COST = 100.0  # cost of one blocking disc in the free-heading search (rad)


def heading_fan(step: float, device: torch.device | str | None = None) -> torch.Tensor:
    """``(F,)`` candidate offsets from a desired heading every ``step`` degrees over [-180,
    180), rad: :func:`free_heading`'s ``fan``."""
    return torch.deg2rad(torch.arange(-180.0, 180.0, float(step), device=device))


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
        aim_margin: the tangents aim at the inflated disc grown by this, m (the classical
            controller's leader and followers use the default).
        turn_weight: weight of the turn away from the current heading in the cost (the
            classical controller's: the default).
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
        fan = heading_fan(10.0, dev)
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
