"""Obstacle layouts: random ones for training, the fixed evaluation bank, explicit ones.

A layout is a tensor ``(..., max_obstacles, 3)`` of discs ``(x, y, radius)`` in the world frame
(m). Unused entries are *inactive*: radius 0, centred far outside the map, so that no test ever
sees them and no mask is needed downstream.
"""

from __future__ import annotations

import functools
from collections.abc import Sequence

import torch

from formation.config import EnvConfig

__all__ = [
    "leader_blind",
    "sample_layouts",
    "evaluation_bank",
    "validation_bank",
    "explicit_layout",
    "clear_starts",
    "INACTIVE",
    "VALIDATION_START",
]

INACTIVE = 1.0e6
"""Coordinate of inactive discs, m: far beyond any map and sensing range."""

_CANDIDATES = 16  # candidate discs drawn per obstacle slot; all failing leaves the slot empty


def _inactive(shape: Sequence[int], device: torch.device | str = "cpu") -> torch.Tensor:
    out = torch.zeros(*shape, 3, device=device)
    out[..., :2] = INACTIVE
    return out


def sample_layouts(
    num: int,
    config: EnvConfig,
    generator: torch.Generator,
    leader_start: torch.Tensor,
    device: torch.device | str = "cpu",
) -> torch.Tensor:
    """Draws ``num`` random layouts at once (docs/task.md, *Obstacles*).

    Each layout has between ``min_obstacles`` and ``max_obstacles`` discs of radius
    ``[min_obstacle_radius, max_obstacle_radius]``, centres uniform over the map, none
    overlapping another (plus ``obstacle_gap``), none closer than ``start_clearance`` to the
    leader's start or ``target_clearance`` to the target (surface distances). Rejection sampling
    is vectorised over layouts; the Python loop runs over the (few) obstacle slots only.

    Args:
        num: number of layouts.
        config: the task's parameters.
        generator: the only source of randomness (on ``device``).
        leader_start: ``(2,)`` the leader's start, m.

    Returns:
        ``(num, max_obstacles, 3)`` discs ``(x, y, r)``, inactive entries as described
        above.
    """
    m_max, t = config.obstacles.max_obstacles, _CANDIDATES
    layouts = _inactive((num, max(m_max, 1)), device)
    if m_max == 0 or num == 0:
        return layouts
    count = torch.randint(
        config.obstacles.min_obstacles, m_max + 1, (num,), generator=generator, device=device
    )
    half = config.world.map_half_size
    target = torch.tensor(config.world.target, device=device)
    start = leader_start.to(device)
    # All candidates at once (the same random stream as one draw per slot); the start and
    # target clearances do not depend on the other discs, so they are checked for all slots.
    u = torch.rand(m_max, num, t, 3, generator=generator, device=device)
    centres = (u[..., :2] * 2 - 1) * half  # (m, num, t, 2)
    radii = config.obstacles.min_obstacle_radius + u[..., 2] * (
        config.obstacles.max_obstacle_radius - config.obstacles.min_obstacle_radius
    )
    clear = (
        torch.linalg.vector_norm(centres - start, dim=-1) > config.obstacles.start_clearance + radii
    )
    clear &= (
        torch.linalg.vector_norm(centres - target, dim=-1)
        > config.obstacles.target_clearance + radii
    )
    pick = torch.arange(num, device=device)
    for k in range(m_max):
        centre, radius, ok = centres[k], radii[k], clear[k]
        if k:
            placed = layouts[:, :k]  # (num, k, 3)
            gap = torch.linalg.vector_norm(centre.unsqueeze(2) - placed[:, None, :, :2], dim=-1)
            ok = ok & (
                gap > radius.unsqueeze(2) + placed[:, None, :, 2] + config.obstacles.obstacle_gap
            ).all(-1)
        first = torch.argmax(ok.to(torch.int8), dim=1)  # first valid candidate (0 if none)
        accept = ok[pick, first] & (k < count)
        disc = torch.cat((centre[pick, first], radius[pick, first].unsqueeze(-1)), dim=-1)
        layouts[:, k] = torch.where(accept.unsqueeze(-1), disc, layouts[:, k])
    return layouts


VALIDATION_START = 100_000
"""Index of the first validation layout: far from the evaluation bank's 0..eval_bank_size-1."""


@functools.lru_cache(maxsize=8)
def _bank(config: EnvConfig, first: int, size: int) -> torch.Tensor:
    config = config.evaluation()  # never the training-only follower-only discs
    start = torch.tensor(config.world.leader_start)
    layouts = []
    for i in range(first, first + size):
        # Layout i comes from seed 2*i+1; training generators are seeded with even numbers
        # (see FormationEnv._set_seed), so no training layout shares a bank seed.
        gen = torch.Generator().manual_seed(2 * i + 1)
        layouts.append(sample_layouts(1, config, gen, start))
    return torch.cat(layouts)


def evaluation_bank(config: EnvConfig | None = None) -> torch.Tensor:
    """The fixed evaluation layouts (docs/task.md, *Obstacles*), the same for every policy and
    formation.

    Layout ``i`` (``0 <= i < eval_bank_size``) is drawn alone from the seed ``2*i + 1`` with the
    paper's leader start, whatever formation is evaluated on it.

    Returns:
        ``(eval_bank_size, max_obstacles, 3)`` a fresh copy (CPU).
    """
    config = config or EnvConfig()
    return _bank(config, 0, config.obstacles.eval_bank_size).clone()


def validation_bank(config: EnvConfig | None = None, size: int | None = None) -> torch.Tensor:
    """Layouts for model selection during training, disjoint from the evaluation bank.

    Layout ``i`` is drawn like bank layouts, from seed ``2*(VALIDATION_START + i) + 1``, so
    choosing a checkpoint on these never looks at the evaluation bank.

    Returns:
        ``(size or eval_bank_size, max_obstacles, 3)`` a fresh copy (CPU).
    """
    config = config or EnvConfig()
    return _bank(config, VALIDATION_START, size or config.obstacles.eval_bank_size).clone()


def explicit_layout(
    obstacles: Sequence[Sequence[float]] | torch.Tensor, config: EnvConfig
) -> torch.Tensor:
    """Validates a user-given layout: a list of discs ``(x, y, radius)``, m.

    Returns:
        ``(max(len, 1), 3)``; an empty list gives one inactive disc (an empty map).

    Raises:
        ValueError: not a list of discs, a disc that is not three finite numbers, or a
            radius ``<= 0``; the message names the disc.
    """
    try:
        data = torch.as_tensor(obstacles, dtype=torch.float32) if len(obstacles) else None
    except (TypeError, ValueError, RuntimeError) as err:
        raise ValueError(
            f"obstacles must be a list of (x, y, radius) discs of numbers, got {obstacles!r} "
            f"({err})"
        ) from None
    if data is None:
        return _inactive((1,))
    if data.ndim != 2 or data.shape[-1] != 3:
        raise ValueError(
            f"obstacles must be a list of (x, y, radius) discs, got shape {tuple(data.shape)}"
        )
    bad = torch.nonzero(~torch.isfinite(data).all(-1)).flatten()
    if len(bad):
        raise ValueError(f"obstacle {int(bad[0])} is not finite: {data[bad[0]].tolist()}")
    bad = torch.nonzero(data[:, 2] <= 0).flatten()
    if len(bad):
        raise ValueError(f"obstacle {int(bad[0])} has radius {float(data[bad[0], 2])} <= 0")
    return data


def clear_starts(layouts: torch.Tensor, starts: torch.Tensor, clearance: float) -> torch.Tensor:
    """Deactivates every disc whose surface comes within ``clearance`` of a vehicle's start.

    Args:
        layouts: ``(B, M, 3)`` discs.
        starts: ``(n, 2)`` the vehicles' start positions, m.
        clearance: m (the vehicle radius should be included).

    Returns:
        ``(B, M, 3)`` a new tensor.
    """
    gap = torch.cdist(layouts[..., :2], starts.to(layouts).expand(layouts.shape[0], -1, -1))
    blocked = (gap < layouts[..., 2:3] + clearance).any(-1, keepdim=True)
    return torch.where(blocked, _inactive(layouts.shape[:-1], layouts.device), layouts)


def fixed_layouts(
    obstacles: str | Sequence[Sequence[float]] | torch.Tensor,
    config: EnvConfig,
    b: int,
    starts: torch.Tensor,
    bank_offset: int,
    clearance: float,
) -> torch.Tensor:
    """The layouts of ``b`` envs whose obstacles do not change between episodes, ``(b, M, 3)``.

    Args:
        obstacles: ``"bank"`` (env ``i`` gets bank layout ``(bank_offset + i) % size``),
            ``"validation"``, a list of discs ``(x, y, radius)`` for every env, or a tensor
            ``(b, M, 3)`` of per-env layouts, m.
        config: the env's config.
        b: number of envs.
        starts: ``(n, 2)`` the vehicles' starts, the leader first, m: bank and validation
            discs within ``clearance`` of one are deactivated, and those within
            ``obstacles.start_clearance`` of the leader's (the banks are drawn around the
            paper's leader start; a formation moved inward starts its leader elsewhere).
    """
    cfg = config
    if isinstance(obstacles, str):
        if obstacles not in ("bank", "validation"):
            raise ValueError(
                "obstacles must be None, 'bank', 'validation', a list or a tensor, "
                f"got {obstacles!r}"
            )
        bank = evaluation_bank(cfg) if obstacles == "bank" else validation_bank(cfg)
        index = (torch.arange(b) + int(bank_offset)) % bank.shape[0]
        layouts = clear_starts(bank[index], starts, clearance)
        layouts = clear_starts(layouts, starts[:1], cfg.obstacles.start_clearance)
    elif isinstance(obstacles, torch.Tensor) and obstacles.ndim == 3:
        if obstacles.shape[0] != b or obstacles.shape[-1] != 3:
            raise ValueError(
                f"per-env obstacles must have shape ({b}, M, 3), got {tuple(obstacles.shape)}"
            )
        layouts = torch.stack([explicit_layout(o, cfg) for o in obstacles.cpu()])
    else:
        layouts = explicit_layout(obstacles, cfg).expand(b, -1, -1)
    return layouts


def leader_blind(num_vehicles: int, size: int, follower_only: int) -> torch.Tensor:
    """``(1, n, size)`` bool: true for the leader's row and the last ``follower_only`` discs of a
    layout of ``size`` (the discs that only the followers sense and hit)."""
    blind = torch.zeros(1, num_vehicles, size, dtype=torch.bool)
    blind[0, 0, size - follower_only :] = True
    return blind
