"""The reward terms, each declared once (docs/task.md, *Rewards*).

A :class:`Term` names one part of a group's reward and computes it from the step's
:class:`RewardInputs`. The env sums a group's terms, in declaration order, into its reward and
also returns every term under ``(group, "reward_terms", name)``; the spec's keys and the docs'
table come from :data:`TERMS`. Adding a term touches this module (and its test) only.

Example:
    >>> [t.name for t in TERMS if t.group == "followers"]
    ['formation', 'heading', 'in_slot', 'collision', 'turn_change']
"""

from __future__ import annotations

from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch

from formation.config import EnvConfig

__all__ = [
    "turn_changes",
    "Term",
    "TERMS",
    "RewardInputs",
    "LEADER_TERMS",
    "FOLLOWER_TERMS",
    "reward_terms",
    "markdown_table",
]


class RewardInputs(NamedTuple):
    """What the terms read of one step. Leader entries are ``(B,)``, follower entries
    ``(B, N)``."""

    config: EnvConfig
    distance_before: torch.Tensor
    """The leader's distance to the target at t, m."""
    distance_after: torch.Tensor
    """... at t + 1, m."""
    reached: torch.Tensor
    """bool: the leader reached the target at t + 1."""
    leader_collided: torch.Tensor
    """bool: the leader's own collision (obstacle, route, vehicle, out of map)."""
    leader_surface: torch.Tensor
    """The leader's distance to the nearest obstacle surface it senses, m."""
    half_width: torch.Tensor
    """The formation's half-width the leader works with, m."""
    leader_turn_change: torch.Tensor | None
    """``(omega_t - omega_{t-1}) / (2 leader_max_turn_rate)``; None where the term's weight is
    0."""
    slot_error: torch.Tensor
    """``|p* - p|``, m."""
    slot_distance: torch.Tensor
    """The slot distance d, m."""
    heading_error: torch.Tensor
    """``psi_P - psi``, rad."""
    followers_collided: torch.Tensor
    """bool: the follower's own collision, or its entering a follower-only disc."""
    follower_turn_change: torch.Tensor | None
    """``(omega_t - omega_{t-1}) / (2 follower_max_turn_rate)``; None where the term's weight
    is 0."""


@dataclass(frozen=True)
class Term:
    """One named reward term of a group: ``compute(inputs)`` has the group's shape."""

    name: str
    group: Literal["leader", "followers"]
    doc: str
    compute: Callable[[RewardInputs], torch.Tensor]


def _progress(x: RewardInputs) -> torch.Tensor:
    step = x.config.vehicles.leader_speed * x.config.world.dt
    return ((x.distance_before - x.distance_after) / step).clamp(-1.0, 1.0)


def _clearance_needed(x: RewardInputs) -> torch.Tensor:
    """The room the leader's formation needs from an obstacle surface, m: its half-width +
    vehicle_radius + leader_clearance_margin."""
    r = x.config.rewards
    return x.half_width + (x.config.vehicles.vehicle_radius + r.leader_clearance_margin)


def _clearance(x: RewardInputs) -> torch.Tensor:
    fraction = x.leader_surface / _clearance_needed(x)
    return -x.config.rewards.leader_clearance_weight * (1.0 - fraction).clamp(0.0, 1.0)


def _leader_turn_change(x: RewardInputs) -> torch.Tensor:
    r, fraction = x.config.rewards, x.leader_turn_change
    if fraction is None:
        return -r.leader_turn_change_weight * torch.zeros_like(x.distance_after).square()
    term = -r.leader_turn_change_weight * fraction.square()
    if r.leader_turn_change_free_distance > 0:  # faded out near obstacles
        room = (x.leader_surface - _clearance_needed(x)) / r.leader_turn_change_free_distance
        term = term * room.clamp(0.0, 1.0)
    return term


def _follower_turn_change(x: RewardInputs) -> torch.Tensor:
    if x.follower_turn_change is None:
        return torch.zeros_like(x.slot_error)
    return -x.config.rewards.follower_turn_change_weight * x.follower_turn_change.square()


TERMS: tuple[Term, ...] = (
    Term(
        "progress",
        "leader",
        "(d_t − d_{t+1}) / (v·dt), clipped to [−1, 1]; d the leader's distance to the target, "
        "v its speed (`vehicles.leader_speed`, `world.dt`)",
        _progress,
    ),
    Term(
        "goal",
        "leader",
        "+`goal_reward` (100) when the leader comes within `world.target_radius` of the "
        "target; the episode ends (success)",
        lambda x: x.reached.to(x.distance_after.dtype) * x.config.rewards.goal_reward,
    ),
    Term(
        "collision",
        "leader",
        "−`collision_penalty` (100) on its own collision: obstacle, along the route, "
        "vehicle–vehicle (also when a follower hits it) or out of map; the episode ends",
        lambda x: (
            x.leader_collided.to(x.distance_after.dtype) * -x.config.rewards.collision_penalty
        ),
    ),
    Term(
        "clearance",
        "leader",
        "−w · clamp(1 − s / c, 0, 1), w = `leader_clearance_weight`, s the leader's distance "
        "to the nearest obstacle surface (m), c = the episode's formation half-width + "
        "`vehicle_radius` + `leader_clearance_margin` (m): room for the outer followers to pass",
        _clearance,
    ),
    Term(
        "turn_change",
        "leader",
        "−w · ((ω_t − ω_{t−1}) / (2 · `leader_max_turn_rate`))², w = `leader_turn_change_weight`, "
        "times clamp((s − c) / D, 0, 1) when D = `leader_turn_change_free_distance` > 0 (s, c as "
        "in `clearance`): full weight in open space, nothing where the formation needs room to "
        "turn away from an obstacle",
        _leader_turn_change,
    ),
    Term(
        "formation",
        "followers",
        "−min(‖e_j‖ / d_j, `formation_error_cap`), e_j = p*_j − p_j the slot error",
        lambda x: -(x.slot_error / x.slot_distance).clamp_max(x.config.rewards.formation_error_cap),
    ),
    Term(
        "heading",
        "followers",
        "−`heading_weight` · (1 − cos(ψ_P − ψ_j)) / 2",
        lambda x: -x.config.rewards.heading_weight * 0.5 * (1.0 - torch.cos(x.heading_error)),
    ),
    Term(
        "in_slot",
        "followers",
        "+`in_slot_bonus` while ‖e_j‖ < `in_slot_radius` (m)",
        lambda x: (
            (x.slot_error < x.config.rewards.in_slot_radius).to(x.slot_error.dtype)
            * x.config.rewards.in_slot_bonus
        ),
    ),
    Term(
        "collision",
        "followers",
        "−`collision_penalty` on its own collision (the episode ends), and once on entering a "
        "follower-only disc (nothing ends)",
        lambda x: x.followers_collided.to(x.slot_error.dtype) * -x.config.rewards.collision_penalty,
    ),
    Term(
        "turn_change",
        "followers",
        "−w · ((ω_t − ω_{t−1}) / (2 · `follower_max_turn_rate`))², w = "
        "`follower_turn_change_weight`: a follower's heading is its own followers' slot frame",
        _follower_turn_change,
    ),
)
"""Every reward term, in summation order within each group."""

LEADER_TERMS = tuple(t.name for t in TERMS if t.group == "leader")
FOLLOWER_TERMS = tuple(t.name for t in TERMS if t.group == "followers")


def turn_changes(
    config: EnvConfig, omega: torch.Tensor, last: torch.Tensor
) -> tuple[torch.Tensor | None, torch.Tensor | None]:
    """The changes from the last applied turn rates ``last`` to ``omega`` ``(B, n)`` (rad/s),
    over twice the limit: ``(B,)`` the leader's and ``(B, N)`` the followers', where a reward
    term weighs them (None elsewhere)."""
    leader = followers = None
    if config.rewards.leader_turn_change_weight > 0:
        leader = (omega[:, 0] - last[:, 0]) / (2 * config.vehicles.leader_max_turn_rate)
    if config.rewards.follower_turn_change_weight > 0:
        followers = (omega[:, 1:] - last[:, 1:]) / (2 * config.vehicles.follower_max_turn_rate)
    return leader, followers


def reward_terms(inputs: RewardInputs) -> dict[str, dict[str, torch.Tensor]]:
    """Every term of both groups, as the env returns them: ``{"leader": {name: (B, 1, 1)},
    "followers": {name: (B, N, 1)}}``."""
    out: dict[str, dict[str, torch.Tensor]] = {"leader": {}, "followers": {}}
    for term in TERMS:
        value = term.compute(inputs)
        out[term.group][term.name] = (
            value.view(-1, 1, 1) if term.group == "leader" else value.unsqueeze(-1)
        )
    return out


def markdown_table(group: str) -> str:
    """The docs' table of ``group``'s reward terms (``docs/task.md``, *Rewards*), in summation
    order."""
    rows = ["| term | value |", "|---|---|"]
    rows += [f"| `{t.name}` | {t.doc} |" for t in TERMS if t.group == group]
    return "\n".join(rows) + "\n"
