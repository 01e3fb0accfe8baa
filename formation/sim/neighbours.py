"""Vehicle–vehicle search on a uniform grid (a cell list), for large formations.

The pairwise path (:func:`formation.sim.sensing.pairwise_offsets`, every pair of vehicles of
an env) costs ``n^2`` per env; here every vehicle of every env is put in a square cell of a
grid, the vehicles are sorted by cell, and a vehicle is only paired with the vehicles of the
cells around its own: about ``n`` times the vehicles per cell. All envs share one sorted
array (the env is the leading part of a cell's key), so there is no Python loop over vehicles
or envs, only over the few cell offsets; the number of candidate pairs is read back to the
host (a few syncs per call).

The answers are exactly the pairwise path's: the candidate pairs are a superset of the pairs
that can matter (the cell size carries a margin for float rounding), and every quantity that
decides an answer is computed with the same float operations on the same operands as the
pairwise path, so the same comparisons come out the same way.

* :func:`vehicle_hits`: which vehicles come closer than ``2 r`` to another one over the step
  (cells of ``2 r`` and twice the longest step of any vehicle: a pair that comes that close
  ends the step in the same or adjacent cells).
* :func:`nearest_others`: each follower's ``K'`` nearest other vehicles within the sensing
  range, ranked as :func:`formation.sim.sensing.neighbour_features` ranks them (ties to the
  lower vehicle index): cells of a whole fraction of the sensing range, the 3x3 cells around
  every follower first, then ring after ring of cells only for the followers whose ``K'``-th
  nearest could still lie farther out, until the rings cover the range.

Which path runs is decided by the number of vehicles (:func:`use_grid`); both functions return
``None`` where the grid cannot be used (non-finite positions), and the caller falls back to the
pairwise path.
"""

from __future__ import annotations

import contextlib
import math
from collections.abc import Iterator
from typing import Literal

import torch

from formation.sim.geometry import closest_approach_distance_sq

__all__ = [
    "GRID_MIN_VEHICLES",
    "NEIGHBOUR_CELL",
    "use_grid",
    "forced_search",
    "vehicle_hits",
    "nearest_others",
]

GRID_MIN_VEHICLES = 64
"""Formations of at least this many vehicles use the grid; smaller ones the pairwise path,
which is faster there (``docs/benchmarks.md``, *Environment throughput*)."""

NEIGHBOUR_CELL = 25.0
"""The largest side of the neighbour search's cells, m (the sensing range divided into whole
cells): about the spacing of a formation's nearest vehicles, so that most followers find their
``K'`` nearest in their 3x3 cells."""

_CELLS_PER_VEHICLE = 8
"""At most this many cells per vehicle (and 16 more) in each env's box of cells."""
_REL = 1e-4
"""Relative float margin: a float32 position's cell, and the squared distance of two of them,
are exact to a few parts in 10^7 (of the largest coordinate), far inside this."""
_INDEX_BITS = 21
"""A candidate's rank key is ``(float bits of its squared distance) << 21 | vehicle index``."""
_NONE = torch.iinfo(torch.int64).max
_HALF = ((1, 0), (-1, 1), (0, 1), (1, 1))  # with the own cell: every adjacent pair once


_forced: str | None = None


def use_grid(num_vehicles: int) -> bool:
    """Whether formations of ``num_vehicles`` use the grid (else the pairwise path)."""
    if _forced is not None:
        return _forced == "grid"
    return num_vehicles >= GRID_MIN_VEHICLES


@contextlib.contextmanager
def forced_search(path: Literal["pairwise", "grid"]) -> Iterator[None]:
    """Within the block, formations of every size take ``path`` (tests and benchmarks compare
    the two; the grid still falls back to pairs where it returns ``None``).

    Example:
        >>> with forced_search("pairwise"):
        ...     use_grid(729)
        False
    """
    global _forced
    if path not in ("pairwise", "grid"):
        raise ValueError(f"path must be 'pairwise' or 'grid', got {path!r}")
    prior, _forced = _forced, path
    try:
        yield
    finally:
        _forced = prior


def _ring(level: int) -> list[tuple[int, int]]:
    """The cell offsets at Chebyshev distance ``level`` (>= 1), ``8 level`` of them."""
    span = range(-level, level + 1)
    return [(dx, dy) for dy in span for dx in span if max(abs(dx), abs(dy)) == level]


class _Grid:
    """Every vehicle of every env in a square cell of side at least ``cell``, sorted by cell.

    The cells of all envs make one dense table: each env's own box of cells with ``reach``
    empty cells around it, so that offsets up to ``reach`` cells never leave the env. Where the
    vehicles of an env spread over more than :data:`_CELLS_PER_VEHICLE` cells each, the side
    grows by a whole factor (:attr:`cell`).

    Args:
        position: ``(B, n, 2)`` world frame, m.
        cell: the smallest cell side, m.
        reach: the largest cell offset that will be asked for.
    """

    def __init__(self, position: torch.Tensor, cell: float, reach: int) -> None:
        b, n = position.shape[:2]
        dev = position.device
        budget = _CELLS_PER_VEHICLE * n + 16
        for _ in range(4):  # one host sync each; a second only where vehicles spread widely
            c = torch.floor(position / cell).to(torch.int64)
            c = c - c.amin(1, keepdim=True) + reach
            width, height = (int(v) for v in (c.amax((0, 1)) + reach + 1).tolist())
            inner = (width - 2 * reach) * (height - 2 * reach)
            if inner <= budget:
                break
            cell *= math.ceil(math.sqrt(inner / budget))
        self.ok = inner <= budget
        self.cell, self.width = cell, width
        env = torch.arange(b, device=dev).unsqueeze(-1)
        self.key = ((env * height + c[..., 1]) * width + c[..., 0]).flatten()  # (B n,)
        self.order = torch.sort(self.key, stable=True).indices  # within a cell: by index
        self.count = torch.bincount(self.key, minlength=b * width * height)
        self.start = torch.cumsum(self.count, 0) - self.count
        self.rank = torch.empty_like(self.order).scatter_(
            0, self.order, torch.arange(self.order.numel(), device=dev)
        )

    def pairs(
        self, offsets: list[tuple[int, int]] | None = None, queries: torch.Tensor | None = None
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Candidate pairs ``(row, other)``, ``(T,)`` each.

        Every vehicle ``other`` (a flat index ``env * n + vehicle``) of the cells at
        ``offsets`` from vehicle ``queries[row]``'s (``queries``: flat indices). Without
        ``offsets``, every pair of vehicles of all envs in the same or adjacent cells, once:
        ``row`` is then a flat index too.
        """
        key = self.key if queries is None else self.key.index_select(0, queries)
        starts, counts = [], []
        if offsets is None:  # the own cell: the vehicles after the query in the sorted order
            starts.append(self.rank + 1)
            counts.append(self.start.index_select(0, key) + self.count.index_select(0, key))
            counts[-1] -= starts[-1]
            offsets = _HALF
        for dx, dy in offsets:
            target = key + (dy * self.width + dx)
            starts.append(self.start.index_select(0, target))
            counts.append(self.count.index_select(0, target))
        per_query = len(starts)
        starts, counts = torch.stack(starts, -1).flatten(), torch.stack(counts, -1).flatten()
        total = int(counts.sum())  # one host sync
        seg = torch.repeat_interleave(
            torch.arange(counts.numel(), device=key.device), counts, output_size=total
        )
        place = (starts - torch.cumsum(counts, 0) + counts).index_select(0, seg)
        place += torch.arange(total, device=key.device)
        return seg.div_(per_query, rounding_mode="floor"), self.order.index_select(0, place)


def _key_of(dist_sq: float, device: torch.device) -> torch.Tensor:
    """``(1,)``: the smallest rank key of a squared distance of at least ``dist_sq``."""
    value = torch.tensor([dist_sq], dtype=torch.float32, device=device)
    return value.view(torch.int32).to(torch.int64) << _INDEX_BITS


def _minus(values: torch.Tensor, a: torch.Tensor, b: torch.Tensor) -> torch.Tensor:
    """``values[a] - values[b]``."""
    return values.index_select(0, a) - values.index_select(0, b)


def _magnitude(*positions: torch.Tensor) -> torch.Tensor:
    """0-d: the largest coordinate magnitude, m (``inf`` or ``nan`` where one is not finite)."""
    return torch.stack([p.abs().amax() for p in positions]).amax()


def vehicle_hits(
    old_pos: torch.Tensor, pos: torch.Tensor, vehicle_radius: float
) -> torch.Tensor | None:
    """Which vehicles come closer than ``2 r`` to another vehicle of their env over the step.

    The same answer as the pairwise check of
    :func:`formation.sim.collisions.collision_codes`: the closest approach of the two chords,
    from the same differences of the same coordinates (the closest approach of ``i`` to ``j``
    and of ``j`` to ``i`` are the same float). Two vehicles that come closer than ``2 r`` end
    the step closer than ``2 r`` and both steps, so the cells are that long.

    Args:
        old_pos, pos: ``(B, n, 2)`` positions before and after the step, world frame, m.
        vehicle_radius: m.

    Returns:
        ``(B, n)`` bool, or ``None`` where a position is not finite.
    """
    b, n = pos.shape[:2]
    r = vehicle_radius
    step = pos - old_pos
    longest = torch.addcmul(step[..., 0] ** 2, step[..., 1], step[..., 1]).amax().sqrt()
    magnitude, longest = torch.stack((_magnitude(old_pos, pos), longest)).tolist()  # a sync
    if not math.isfinite(magnitude + longest):
        return None
    grid = _Grid(pos, (2 * r + 2 * longest) * (1 + _REL) + _REL * magnitude + 1e-6, 1)
    if not grid.ok:
        return None
    a, o = grid.pairs()
    x0, y0, x1, y1 = (v.flatten() for v in (*old_pos.unbind(-1), *pos.unbind(-1)))
    gap_sq = closest_approach_distance_sq(*(_minus(v, a, o) for v in (x0, y0, x1, y1)))
    hit = (gap_sq < 4 * r * r).to(pos.dtype)
    hits = torch.zeros(b * n, dtype=pos.dtype, device=pos.device)
    hits.index_add_(0, a, hit).index_add_(0, o, hit)
    return (hits > 0).view(b, n)


def nearest_others(
    position: torch.Tensor, k: int, sensing_range: float
) -> tuple[torch.Tensor, torch.Tensor] | None:
    """Each follower's ``k`` nearest other vehicles within ``sensing_range``, nearest first.

    The ranking of :func:`formation.sim.sensing.neighbour_features`: by the same float of the
    squared distance, ties to the lower vehicle index. The search widens ring by ring of cells
    around each follower until its ``k``-th nearest is closer than any vehicle outside the
    rings can be, or the rings cover the sensing range.

    Args:
        position: ``(B, n, 2)`` all vehicles, the leader first, world frame, m.
        k: how many per follower.
        sensing_range: m.

    Returns:
        ``(index, empty)``, ``(B, n - 1, k)`` each: the vehicles' indices in their env, and
        where no vehicle within range is left for the slot (``index`` is then the follower
        itself); or ``None`` where a position is not finite (or not float32, or n >= 2**21).
    """
    b, n = position.shape[:2]
    dev = position.device
    if position.dtype != torch.float32 or n >= 2**_INDEX_BITS:  # the rank keys' layout
        return None
    magnitude = float(_magnitude(position))  # one host sync
    if not math.isfinite(magnitude):
        return None
    slack = _REL * magnitude  # m, beyond any rounding of a cell index or a distance

    def sure(levels: int, cell: float) -> float:
        """How near a vehicle outside ``levels`` rings of cells can not be, m."""
        return max(levels * cell * (1 - _REL) - slack, 0.0)

    levels = max(1, math.ceil(sensing_range / NEIGHBOUR_CELL))
    grid = _Grid(position, (sensing_range + slack) / levels / (1 - _REL) + 1e-6, levels)
    if not grid.ok:
        return None
    while levels > 1 and sure(levels - 1, grid.cell) >= sensing_range:  # the cells grew
        levels -= 1
    x, y = position[..., 0].flatten(), position[..., 1].flatten()
    vehicle = torch.arange(n, device=dev).repeat(b)

    def ranked(query: torch.Tensor, other: torch.Tensor) -> torch.Tensor:
        """The rank key of each candidate ``(query, other)`` (flat indices)."""
        px, py = _minus(x, query, other), _minus(y, query, other)
        dist_sq = torch.addcmul(px * px, py, py)  # the pairwise path's float, >= 0
        return dist_sq.view(torch.int32).to(torch.int64) << _INDEX_BITS

    def smallest(rows: int, row: torch.Tensor, key: torch.Tensor) -> torch.Tensor:
        """``(rows, k)``: the ``k`` smallest keys of each row, ascending."""
        out = []
        for slot in range(k):
            first = torch.full((rows,), _NONE, dtype=torch.int64, device=dev)
            out.append(first.scatter_reduce_(0, row, key, "amin"))
            if slot + 1 < k:  # the next slot: each row's first left out
                key = torch.where(key == first.index_select(0, row), _NONE, key)
        return torch.stack(out, -1)

    # The 3x3 cells around every vehicle: each pair once, ranked for both of its vehicles.
    a, o = grid.pairs()
    key = ranked(a, o)
    rows = torch.cat((a, o))
    key = torch.cat((key | vehicle.index_select(0, o), key | vehicle.index_select(0, a)))
    best = result = smallest(b * n, rows, key)
    queries = torch.arange(b * n, device=dev)
    for level in range(2, levels + 1):  # the followers not certain yet: the next ring
        bound = _key_of(sure(level - 1, grid.cell) ** 2, dev)
        unsure = ((best[:, -1] >= bound) & (vehicle.index_select(0, queries) > 0)).nonzero()
        if unsure.numel() == 0:  # one host sync
            break
        unsure = unsure.squeeze(-1)
        queries, prior = queries.index_select(0, unsure), best.index_select(0, unsure)
        row, other = grid.pairs(_ring(level), queries)
        key = ranked(queries.index_select(0, row), other) | vehicle.index_select(0, other)
        row = torch.cat((row, torch.arange(queries.numel(), device=dev).repeat_interleave(k)))
        best = smallest(queries.numel(), row, torch.cat((key, prior.flatten())))
        result = result.index_copy(0, queries, best)
    # Beyond the sensing range: nothing (they rank after every vehicle within it).
    result = torch.where(result < _key_of(sensing_range**2, dev), result, _NONE)
    result = result.view(b, n, k)[:, 1:]
    empty = result == _NONE
    itself = torch.arange(1, n, device=dev).view(1, -1, 1)
    return torch.where(empty, itself, result & ((1 << _INDEX_BITS) - 1)), empty
