"""Batched planar geometry: frames, segment–disc tests and nearest-k selection.

All positions are in the world frame (m) unless a name says ``body``: a body frame has its x
axis along the vehicle's heading and its y axis to the vehicle's left.
"""

from __future__ import annotations

import torch

__all__ = [
    "planar_norm",
    "to_body_frame",
    "segment_point_distance",
    "closest_approach_distance",
    "nearest_k",
]


def planar_norm(vectors: torch.Tensor, keepdim: bool = False) -> torch.Tensor:
    """Length of ``(*batch, 2)`` vectors (faster than a norm over a last axis of size 2)."""
    out = torch.hypot(vectors[..., 0], vectors[..., 1])
    return out.unsqueeze(-1) if keepdim else out


def to_body_frame(vectors: torch.Tensor, heading: torch.Tensor) -> torch.Tensor:
    """Rotates world-frame vectors into a vehicle's body frame.

    Args:
        vectors: ``(*batch, 2)`` world frame.
        heading: ``(*batch,)`` the vehicle's heading, rad (broadcast against ``vectors[..., 0]``).

    Returns:
        ``(*batch, 2)``: (forward, left) components.
    """
    c, s = torch.cos(heading), torch.sin(heading)
    x, y = vectors[..., 0], vectors[..., 1]
    return torch.stack((c * x + s * y, -s * x + c * y), dim=-1)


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
    # Component-wise: a norm or a sum over a last axis of size 2 is much slower than this.
    sx = (end[..., 0] - start[..., 0]).unsqueeze(-1)  # (*b, n, 1)
    sy = (end[..., 1] - start[..., 1]).unsqueeze(-1)
    rx = points[..., 0].unsqueeze(-2) - start[..., 0].unsqueeze(-1)  # (*b, n, m)
    ry = points[..., 1].unsqueeze(-2) - start[..., 1].unsqueeze(-1)
    length_sq = (sx * sx + sy * sy).clamp_min(1e-12)
    t = ((rx * sx + ry * sy) / length_sq).clamp(0.0, 1.0)
    return torch.hypot(rx - t * sx, ry - t * sy)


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
    x0, y0 = start[..., 0], start[..., 1]
    rx = x0.unsqueeze(-1) - x0.unsqueeze(-2)  # (*b, n, n) p_i - p_j at t=0
    ry = y0.unsqueeze(-1) - y0.unsqueeze(-2)
    x1, y1 = end[..., 0], end[..., 1]
    dx = (x1.unsqueeze(-1) - x1.unsqueeze(-2)) - rx  # change of p_i - p_j over the step
    dy = (y1.unsqueeze(-1) - y1.unsqueeze(-2)) - ry
    drift_sq = (dx * dx + dy * dy).clamp_min(1e-12)
    t = (-(rx * dx + ry * dy) / drift_sq).clamp(0.0, 1.0)
    return torch.hypot(rx + t * dx, ry + t * dy)


def nearest_k(
    distance: torch.Tensor, k: int, valid: torch.Tensor
) -> tuple[torch.Tensor, torch.Tensor]:
    """Indices of the ``k`` smallest valid distances along the last axis, nearest first.

    Args:
        distance: ``(*batch, m)``.
        k: how many to select; when ``m < k`` the result is padded with invalid entries.
        valid: ``(*batch, m)`` bool, False for entries that must not be selected (out of range,
            inactive, the vehicle itself).

    Returns:
        ``(index, found)``: ``(*batch, k)`` long indices into the last axis (0 where nothing was
        found) and ``(*batch, k)`` bool, True where a valid entry was selected.
    """
    masked = torch.where(valid, distance, torch.full_like(distance, float("inf")))
    m = masked.shape[-1]
    if m < k:
        pad = masked.new_full((*masked.shape[:-1], k - m), float("inf"))
        masked = torch.cat((masked, pad), dim=-1)
    values, index = torch.topk(masked, k, dim=-1, largest=False, sorted=True)
    found = torch.isfinite(values)
    return torch.where(found, index, torch.zeros_like(index)).clamp_max(m - 1), found
