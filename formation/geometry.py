"""Batched planar geometry: frames, segment–disc tests and nearest-k selection.

All positions are in the world frame (m) unless a name says ``body``: a body frame has its x
axis along the vehicle's heading and its y axis to the vehicle's left.
"""

from __future__ import annotations

import torch

__all__ = [
    "to_body_frame",
    "segment_point_distance",
    "closest_approach_distance",
    "nearest_k",
]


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
    seg = (end - start).unsqueeze(-2)  # (*b, n, 1, 2)
    rel = points.unsqueeze(-3) - start.unsqueeze(-2)  # (*b, n, m, 2)
    length_sq = (seg * seg).sum(-1).clamp_min(1e-12)
    t = ((rel * seg).sum(-1) / length_sq).clamp(0.0, 1.0)
    closest = seg * t.unsqueeze(-1)
    return torch.linalg.vector_norm(rel - closest, dim=-1)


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
    rel0 = start.unsqueeze(-2) - start.unsqueeze(-3)  # (*b, n, n, 2) p_i - p_j at t=0
    rel1 = end.unsqueeze(-2) - end.unsqueeze(-3)
    drift = rel1 - rel0
    drift_sq = (drift * drift).sum(-1).clamp_min(1e-12)
    t = (-(rel0 * drift).sum(-1) / drift_sq).clamp(0.0, 1.0)
    return torch.linalg.vector_norm(rel0 + drift * t.unsqueeze(-1), dim=-1)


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
