"""Batched planar geometry: frames, segment–disc tests and nearest-k selection.

All positions are in the world frame (m) unless a name says ``body``: a body frame has its x
axis along the vehicle's heading and its y axis to the vehicle's left.
"""

from __future__ import annotations

import torch

__all__ = [
    "planar_norm",
    "to_body_frame",
    "body_components",
    "segment_point_distance",
    "segment_point_distance_sq",
    "closest_approach_distance",
    "closest_approach_distance_sq",
    "smallest_k",
    "push_out_of_discs",
    "of_vehicles",
]

# Performance notes for the CPU kernels these functions run on (measured at 1024 envs x 9
# vehicles, torch 2.14): ops over a last axis of size 2 (stack(..., -1), norms, hypot of strided
# views) and torch.where / masked_fill over large tensors are several times slower than
# component-wise arithmetic on contiguous (*batch, n, m) tensors, so the hot paths below keep x
# and y apart and compare squared distances.


def planar_norm(vectors: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """Length of ``(*batch, 2)`` vectors (faster than a norm over a last axis of size 2)."""
    x, y = vectors[..., 0], vectors[..., 1]
    out = torch.addcmul(x * x, y, y).sqrt_()
    return out.unsqueeze(-1) if keepdim else out


def to_body_frame(vectors: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Rotates world-frame vectors into a vehicle's body frame.

    Args:
        vectors: ``(*batch, 2)`` world frame.
        heading: ``(*batch,)`` the vehicle's heading, rad (broadcast against ``vectors[..., 0]``).

    Returns:
        ``(*batch, 2)``: (forward, left) components.
    """
    forward, left = body_components(
        vectors[..., 0], vectors[..., 1], torch.cos(heading), torch.sin(heading)
    )
    return torch.stack((forward, left), dim=-1)


def body_components(
    x: torch.Tensor, y: torch.Tensor, cos_heading: torch.Tensor, sin_heading: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """:func:`to_body_frame` on separate components: world ``(x, y)`` to ``(forward, left)``.

    ``cos_heading`` and ``sin_heading`` broadcast against ``x`` and ``y``.
    """
    return x * cos_heading + y * sin_heading, y * cos_heading - x * sin_heading


def segment_point_distance(
    start: torch.Tensor, end: torch.Tensor, points: torch.Tensor
) -> torch.Tensor:
    """Distance from each point to each segment ``start -> end``.

    Args:
        start: ``(*batch, n, 2)`` segment starts, m.
        end: ``(*batch, n, 2)`` segment ends, m.
        points: ``(*batch, m, 2)`` points (e.g. obstacle centres), m.

    Returns:
        ``(*batch, n, m)`` the shortest distance from point ``j`` to segment ``i``, m. A segment
        of zero length is its start point.
    """
    return segment_point_distance_sq(start, end, points).sqrt_()


def segment_point_distance_sq(
    start: torch.Tensor, end: torch.Tensor, points: torch.Tensor
) -> torch.Tensor:
    """The square of :func:`segment_point_distance`, m^2 (cheaper, for comparisons)."""
    sx = (end[..., 0] - start[..., 0]).unsqueeze(-1)  # (*b, n, 1)
    sy = (end[..., 1] - start[..., 1]).unsqueeze(-1)
    rx = points[..., 0].unsqueeze(-2) - start[..., 0].unsqueeze(-1)  # (*b, n, m)
    ry = points[..., 1].unsqueeze(-2) - start[..., 1].unsqueeze(-1)
    length_sq = torch.addcmul(sx * sx, sy, sy).clamp_min_(1e-12)
    t = (torch.addcmul(rx * sx, ry, sy) / length_sq).clamp_(0.0, 1.0)
    gx, gy = rx - t * sx, ry - t * sy
    return torch.addcmul(gx * gx, gy, gy)


def closest_approach_distance(start: torch.Tensor, end: torch.Tensor) -> torch.Tensor:
    """Smallest distance between every pair of points moving linearly over one step.

    Point ``i`` moves from ``start[i]`` to ``end[i]`` at constant velocity during the step (the
    chord of its arc); this returns the minimum over the step of ``|p_i(t) - p_j(t)|``.

    Args:
        start: ``(*batch, n, 2)`` positions at the start of the step, m.
        end: ``(*batch, n, 2)`` positions at the end of the step, m.

    Returns:
        ``(*batch, n, n)`` symmetric, with the diagonal equal to 0.
    """
    x0, y0, x1, y1 = start[..., 0], start[..., 1], end[..., 0], end[..., 1]
    ex = x1.unsqueeze(-1) - x1.unsqueeze(-2)
    ey = y1.unsqueeze(-1) - y1.unsqueeze(-2)
    rx = x0.unsqueeze(-1) - x0.unsqueeze(-2)
    ry = y0.unsqueeze(-1) - y0.unsqueeze(-2)
    return closest_approach_distance_sq(rx, ry, ex, ey).sqrt_()


def closest_approach_distance_sq(
    rx: torch.Tensor, ry: torch.Tensor, ex: torch.Tensor, ey: torch.Tensor
) -> torch.Tensor:
    """Squared closest approach of pairs from their offsets at the start and end of the step.

    Args:
        rx, ry: ``p_i - p_j`` at the start of the step, any shape, m.
        ex, ey: ``p_i - p_j`` at the end of the step, the same shape, m.

    Returns:
        ``min over t in [0, 1]`` of ``|(r + t (e - r))|^2``, m^2, the same shape.
    """
    dx, dy = ex - rx, ey - ry  # change of p_i - p_j over the step
    drift_sq = torch.addcmul(dx * dx, dy, dy).clamp_min_(1e-12)
    t = (torch.addcmul(rx * dx, ry, dy) / drift_sq).neg_().clamp_(0.0, 1.0)
    gx, gy = torch.addcmul(rx, t, dx), torch.addcmul(ry, t, dy)
    return torch.addcmul(gx * gx, gy, gy)


def smallest_k(values: torch.Tensor, k: int) -> tuple[torch.Tensor, torch.Tensor]:
    """The ``k`` smallest entries along the last axis, ascending, and their indices.

    Faster than ``torch.topk`` for short rows on CPU: repeated ``min`` for ``k <= 2``, an
    ``argsort`` otherwise. Which of two equal entries comes first is not specified (but is
    deterministic).

    Args:
        values: ``(*batch, m)`` with ``m >= k``.

    Returns:
        ``(values, index)``: ``(*batch, k)`` each.
    """
    if k <= 2:
        first, i = values.min(-1, keepdim=True)
        if k == 1:
            return first, i
        rest = values.scatter(-1, i, float("inf"))
        second, j = rest.min(-1, keepdim=True)
        return torch.cat((first, second), -1), torch.cat((i, j), -1)
    index = torch.argsort(values, dim=-1)[..., :k]
    return torch.gather(values, -1, index), index


def push_out_of_discs(
    points: torch.Tensor,
    discs: torch.Tensor,
    gap: float,
    active: torch.Tensor | None = None,
    across: torch.Tensor | None = None,
) -> torch.Tensor:
    """Each point moved out of the disc it lies deepest in, to ``gap`` m beyond its surface;
    points farther than ``gap`` from every disc stay where they are.

    Args:
        points: ``(B, N, 2)`` world frame, m.
        discs: ``(B, M, 3)`` discs ``(x, y, r)``, m.
        gap: m, the distance from a disc surface within which a point counts as inside.
        active: ``(B, N, M)`` bool, the discs that count for each point (None: all).
        across: ``(B, N, 2)`` unit vectors, world frame: when given, each point moves along its
            vector (forwards or backwards, to the side of the centre it lies on) instead of
            radially, so that a point moving across it slides round the disc's edge.

    Returns:
        ``(B, N, 2)``, m. Only the deepest disc is pushed out of: where two inflated discs
        overlap, the point may land inside the other. A point at a disc's very centre goes out
        along +x (or along ``across``).
    """
    dx = points[..., 0].unsqueeze(-1) - discs[:, None, :, 0]  # (B, N, M)
    dy = points[..., 1].unsqueeze(-1) - discs[:, None, :, 1]
    distance = torch.addcmul(dx * dx, dy, dy).sqrt_()
    reach = (discs[:, None, :, 2] + gap).expand_as(distance)
    depth = reach - distance
    if active is not None:
        depth = depth.masked_fill(~active, -torch.inf)
    deepest, index = depth.max(-1, keepdim=True)  # (B, N, 1)
    dx, dy, distance = (torch.gather(v, -1, index) for v in (dx, dy, distance))
    reach = torch.gather(reach, -1, index)
    cx, cy = points[..., :1] - dx, points[..., 1:] - dy  # the deepest disc's centre
    if across is None:
        centred = distance < 1e-9
        scale = reach / distance.clamp_min(1e-9)
        pushed_x = torch.where(centred, reach, dx * scale) + cx
        pushed_y = torch.where(centred, 0.0, dy * scale) + cy
    else:
        ux, uy = across[..., :1], across[..., 1:]
        side = torch.addcmul(dx * ux, dy, uy)  # the offset's component along the vector
        along_x, along_y = dx - side * ux, dy - side * uy  # and the rest
        rest_sq = torch.addcmul(along_x * along_x, along_y, along_y)
        out = (reach * reach - rest_sq).clamp_min(0.0).sqrt_()
        out = torch.where(side < 0, -out, out)
        pushed_x, pushed_y = cx + along_x + out * ux, cy + along_y + out * uy
    inside = deepest > 0
    return torch.cat(
        (
            torch.where(inside, pushed_x, points[..., :1]),
            torch.where(inside, pushed_y, points[..., 1:]),
        ),
        dim=-1,
    )


def of_vehicles(values: torch.Tensor, index: torch.Tensor) -> torch.Tensor:
    """``values[:, index]`` for ``values`` ``(b, n, *rest)``: ``index`` ``(N,)`` picks the same
    vehicles in every env, ``(b, N)`` each env's own (a tree that changes per env)."""
    if index.ndim == 1:
        return values.index_select(1, index)
    shape = (*index.shape, *values.shape[2:])
    return values.gather(1, index.view(*index.shape, *([1] * (values.ndim - 2))).expand(shape))
