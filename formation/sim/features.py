"""The observation features, each declared once (docs/task.md, *Observations*).

A :class:`Feature` names a part of a group's observation: its size, whether the config turns it
on, its bounds and how it is computed from a :class:`Sensed` snapshot. The observation of a
group is its enabled features concatenated in declaration order; the observation sizes, the
views' bounds, the named indices (:func:`feature_slice`) and the docs' tables are all derived
from :data:`FEATURES`. Adding a feature touches this module (and its test) only.

Example:
    >>> from formation.config import EnvConfig
    >>> [name for name, _ in observation_layout(EnvConfig(), "leader")]
    ['target', 'obstacles']
    >>> observation_size(EnvConfig(), "followers")
    29
"""

from __future__ import annotations

import math
from collections.abc import Callable
from dataclasses import dataclass
from typing import Literal, NamedTuple

import torch

from formation.config import EnvConfig, Sensing
from formation.sim.geometry import body_components, of_vehicles
from formation.sim.sensing import NEIGHBOUR_FEATURES, OBSTACLE_FEATURES, Senses, neighbour_features

__all__ = [
    "Feature",
    "FEATURES",
    "Sensed",
    "observation_layout",
    "observation_size",
    "feature_slice",
    "observe",
    "observations",
    "raw_bounds",
    "position_bound",
    "layout_record",
    "LAYOUT_OPTIONS",
    "markdown_table",
]

Group = Literal["leader", "followers"]


class Sensed(NamedTuple):
    """What one group's vehicles sense at one step, the inputs of every feature.

    Shapes: ``b`` envs, ``n`` vehicles of the group. Unused entries of the other group are
    ``None``.
    """

    config: EnvConfig
    obstacle_block: torch.Tensor
    """``(b, n, 4 K)`` :func:`formation.sim.sensing.sense_obstacles`."""
    # leader
    target_distance: torch.Tensor | None = None
    """``(b, 1)`` distance to the target / its distance at the start."""
    target_bearing: torch.Tensor | None = None
    """``(b, 1)`` the target's bearing in the body frame, rad."""
    half_width: torch.Tensor | None = None
    """``(b, 1)`` the formation's half-width the leader works with, m."""
    turn_range: torch.Tensor | None = None
    """``(b, 1)`` the leader's turn range this episode, rad/s."""
    turn_rate: torch.Tensor | None = None
    """``(b, 1)`` the leader's last turn rate, rad/s."""
    # followers
    slot_forward: torch.Tensor | None = None
    """``(b, N)`` slot error ``p* - p`` along the follower's heading, m."""
    slot_left: torch.Tensor | None = None
    """``(b, N)`` slot error to the follower's left, m."""
    slot_distance: torch.Tensor | None = None
    """``(b, N)`` the slot distance d, m."""
    relative_heading: torch.Tensor | None = None
    """``(b, N)`` ``psi_P - psi``, rad."""
    speed: torch.Tensor | None = None
    """``(b, N)`` m/s."""
    parent_speed: torch.Tensor | None = None
    """``(b, N)`` m/s."""
    parent_turn_fraction: torch.Tensor | None = None
    """``(b, N)`` the parent's last turn rate / its limit."""
    neighbour_block: torch.Tensor | None = None
    """``(b, N, 3 K')`` :func:`formation.sim.sensing.neighbour_features`."""
    turn_fraction: torch.Tensor | None = None
    """``(b, N)`` the follower's own last turn rate / its limit."""


def _column(x: torch.Tensor) -> torch.Tensor:
    return x.unsqueeze(-1)


def _always(_: Sensing) -> bool:
    return True


@dataclass(frozen=True)
class Feature:
    """One named part of a group's observation.

    Attributes:
        name: unique within the group.
        group: ``"leader"`` or ``"followers"``.
        doc: what it holds, with units and frame.
        size: its width for a sensing config.
        compute: ``Sensed -> (b, n, size)``.
        bounds: ``env -> (low, high)`` lists of ``size`` values that every observation obeys
            (``env``: a :class:`~formation.sim.env.FormationEnv`).
        enabled: whether a sensing config includes it.
        switch: the ``sensing`` key that turns it on ("" for an always-present feature).
    """

    name: str
    group: Group
    doc: str
    size: Callable[[Sensing], int]
    compute: Callable[[Sensed], torch.Tensor]
    bounds: Callable[[object], tuple[list[float], list[float]]]
    enabled: Callable[[Sensing], bool] = _always
    switch: str = ""


def position_bound(env) -> float:
    """Largest ``|x|`` or ``|y|`` any vehicle can report, m: one step of the fastest vehicle
    beyond the map's edge (a vehicle leaves the map, and ends its episode, at the edge)."""
    cfg = env.config
    top_speed = max(cfg.vehicles.leader_speed, cfg.vehicles.follower_max_speed)
    return cfg.world.map_half_size + top_speed * cfg.world.dt


def _obstacle_bounds(env) -> tuple[list[float], list[float]]:
    rng = env.config.sensing.sensing_range
    radius = float(env.obstacles[..., 2].max()) if env.obstacles.numel() else 0.0
    big = max(float(env.config.obstacles.max_obstacle_radius), radius) / rng
    centre = 1.0 + big  # centre distance < range + radius
    k = env.config.sensing.num_sensed_obstacles
    # forward, left, surface, radius; K each. Inside a disc the surface distance is >= -radius.
    low = [-centre] * k + [-centre] * k + [-big] * k + [0.0] * k
    high = [centre] * k + [centre] * k + [1.0] * k + [big] * k
    return low, high


def _target(s: Sensed) -> torch.Tensor:
    return torch.cat(
        (
            _column(s.target_distance),
            _column(torch.sin(s.target_bearing)),
            _column(torch.cos(s.target_bearing)),
        ),
        dim=-1,
    )


def _target_bounds(env) -> tuple[list[float], list[float]]:
    target = math.hypot(*env.config.world.target)
    far = (target + math.sqrt(2.0) * position_bound(env)) / float(env.initial_distance)
    return [0.0, -1.0, -1.0], [far, 1.0, 1.0]


def _half_width_bounds(env) -> tuple[list[float], list[float]]:
    # a slot's lateral offset <= its chain of slot distances <= their sum, scaled and widened by
    # the training draws at most
    cfg, rnd = env.config, env.config.randomization
    chain = float(env.slot_distance.sum()) * rnd.formation_scale_max
    return [0.0], [chain * rnd.leader_width_scale_max / cfg.sensing.sensing_range]


def _slot_error_bound(env) -> float:
    """``|p* - p| / d`` never exceeds the map's diagonal over the smallest slot distance."""
    d_min = float(env.slot_distance.min()) * env.config.randomization.formation_scale_min
    return 2.0 * math.sqrt(2.0) * position_bound(env) / d_min + 1.0


def _speed_bounds(env) -> tuple[list[float], list[float]]:
    v = env.config.vehicles
    s_lo, s_hi = (
        min(v.leader_speed, v.follower_min_speed),
        max(v.leader_speed, v.follower_max_speed),
    )
    dv = (s_hi - s_lo) / v.follower_max_speed
    return [-dv, v.follower_min_speed / v.follower_max_speed], [dv, 1.0]


def _neighbour_bounds(env) -> tuple[list[float], list[float]]:
    k = env.config.sensing.num_sensed_neighbours
    return [-1.0] * (2 * k) + [0.0] * k, [1.0] * (3 * k)


def _unit(size: int) -> Callable[[object], tuple[list[float], list[float]]]:
    return lambda env: ([-1.0] * size, [1.0] * size)


def _slot_error_fine(s: Sensed) -> torch.Tensor:
    scale = s.config.sensing.slot_error_scale
    return torch.cat(
        (_column(torch.tanh(s.slot_forward / scale)), _column(torch.tanh(s.slot_left / scale))),
        dim=-1,
    )


FEATURES: tuple[Feature, ...] = (
    Feature(
        "target",
        "leader",
        "distance to the target / its distance at the start (1 at the start, 0 at the "
        "target); sin and cos of the target's bearing from the leader's heading",
        lambda c: 3,
        _target,
        _target_bounds,
    ),
    Feature(
        "obstacles",
        "leader",
        "the K nearest obstacles within range, nearest surface first: K forward and K left "
        "components of the centre in the body frame / range, K surface distances / range, K "
        "radii / range (empty: 0, 0, 1, 0)",
        lambda c: OBSTACLE_FEATURES * c.num_sensed_obstacles,
        lambda s: s.obstacle_block,
        _obstacle_bounds,
    ),
    Feature(
        "half_width",
        "leader",
        "the episode's formation half-width (its largest lateral slot offset, m) / range",
        lambda c: 1,
        lambda s: _column(s.half_width / s.config.sensing.sensing_range),
        _half_width_bounds,
        lambda c: c.leader_sees_half_width,
        "leader_sees_half_width",
    ),
    Feature(
        "turn_range",
        "leader",
        "its turn range this episode / `leader_max_turn_rate` (1 without a formation-aware range)",
        lambda c: 1,
        lambda s: _column(s.turn_range / s.config.vehicles.leader_max_turn_rate),
        lambda env: ([0.0], [1.0]),
        lambda c: c.leader_sees_turn_range,
        "leader_sees_turn_range",
    ),
    Feature(
        "turn_rate",
        "leader",
        "its turn rate of the last step / its turn range",
        lambda c: 1,
        lambda s: _column(s.turn_rate / s.turn_range),
        _unit(1),
        lambda c: c.leader_sees_turn_rate,
        "leader_sees_turn_rate",
    ),
    Feature(
        "slot_error",
        "followers",
        "the slot error p*_j − p_j in the follower's body frame (forward, left) / d_j",
        lambda c: 2,
        lambda s: torch.cat(
            (_column(s.slot_forward / s.slot_distance), _column(s.slot_left / s.slot_distance)),
            dim=-1,
        ),
        lambda env: ([-_slot_error_bound(env)] * 2, [_slot_error_bound(env)] * 2),
    ),
    Feature(
        "relative_heading",
        "followers",
        "sin and cos of ψ_P − ψ_j, the heading error to the parent",
        lambda c: 2,
        lambda s: torch.cat(
            (_column(torch.sin(s.relative_heading)), _column(torch.cos(s.relative_heading))),
            dim=-1,
        ),
        _unit(2),
    ),
    Feature(
        "speed",
        "followers",
        "(v_P − v_j) / v_max and v_j / v_max, v_max = `vehicles.follower_max_speed`",
        lambda c: 2,
        lambda s: torch.cat(
            (
                _column((s.parent_speed - s.speed) / s.config.vehicles.follower_max_speed),
                _column(s.speed / s.config.vehicles.follower_max_speed),
            ),
            dim=-1,
        ),
        _speed_bounds,
    ),
    Feature(
        "parent_turn_rate",
        "followers",
        "the parent's turn rate of the last step / the parent's turn-rate limit",
        lambda c: 1,
        lambda s: _column(s.parent_turn_fraction),
        _unit(1),
    ),
    Feature(
        "obstacles",
        "followers",
        "the obstacle block, as the leader's",
        lambda c: OBSTACLE_FEATURES * c.num_sensed_obstacles,
        lambda s: s.obstacle_block,
        _obstacle_bounds,
    ),
    Feature(
        "neighbours",
        "followers",
        "the K' nearest other vehicles within range, nearest first: K' forward and K' left "
        "components of their position in the body frame / range, K' distances / range "
        "(empty: 0, 0, 1)",
        lambda c: NEIGHBOUR_FEATURES * c.num_sensed_neighbours,
        lambda s: s.neighbour_block,
        _neighbour_bounds,
    ),
    Feature(
        "slot_error_fine",
        "followers",
        "tanh(slot error in the body frame / `slot_error_scale`), forward and left: a finer "
        "view of small errors than error / d",
        lambda c: 2,
        _slot_error_fine,
        _unit(2),
        lambda c: c.slot_error_scale > 0,
        "slot_error_scale > 0",
    ),
    Feature(
        "turn_rate",
        "followers",
        "its own turn rate of the last step / `follower_max_turn_rate`",
        lambda c: 1,
        lambda s: _column(s.turn_fraction),
        _unit(1),
        lambda c: c.follower_sees_turn_rate,
        "follower_sees_turn_rate",
    ),
)
"""Every observation feature, in observation order within each group."""


def _features(config: EnvConfig, group: str) -> list[Feature]:
    if group not in ("leader", "followers"):
        raise ValueError(f"group must be 'leader' or 'followers', got {group!r}")
    return [f for f in FEATURES if f.group == group and f.enabled(config.sensing)]


def observation_layout(config: EnvConfig, group: str) -> list[tuple[str, slice]]:
    """The enabled features of ``group`` and where each lies in its observation."""
    layout, start = [], 0
    for feature in _features(config, group):
        size = feature.size(config.sensing)
        layout.append((feature.name, slice(start, start + size)))
        start += size
    return layout


def layout_record(config: EnvConfig) -> dict[str, list[list]]:
    """Both groups' observation layouts as plain data, ``{group: [[name, start, stop], ...]}``:
    what a checkpoint records of the observations its actors read."""
    return {
        group: [
            [name, where.start, where.stop] for name, where in observation_layout(config, group)
        ]
        for group in ("leader", "followers")
    }


def observation_size(config: EnvConfig, group: str) -> int:
    """The width of ``group``'s observation."""
    return sum(f.size(config.sensing) for f in _features(config, group))


def feature_slice(config: EnvConfig, group: str, name: str) -> slice:
    """Where feature ``name`` lies in ``group``'s observation; ``KeyError`` if it is off."""
    for feature, where in observation_layout(config, group):
        if feature == name:
            return where
    raise KeyError(f"{group} observation has no feature {name!r} in this config")


def observe(group: str, sensed: Sensed) -> torch.Tensor:
    """``group``'s observation, ``(b, n, observation_size)``: its enabled features in order."""
    return torch.cat([f.compute(sensed) for f in _features(sensed.config, group)], dim=-1)


def raw_bounds(env, group: str) -> tuple[list[float], list[float]]:
    """Per-component ``(low, high)`` that every observation of ``group`` of ``env`` obeys,
    derived from its geometry and config (every follower shares one bound: the smallest slot
    distance's)."""
    low: list[float] = []
    high: list[float] = []
    for feature in _features(env.config, group):
        lo, hi = feature.bounds(env)
        low += lo
        high += hi
    return low, high


def observations(
    config: EnvConfig,
    state: tuple[torch.Tensor, torch.Tensor, torch.Tensor, torch.Tensor],
    senses: Senses,
    slots: torch.Tensor,
    parent_index: torch.Tensor,
    max_turn_rate: torch.Tensor,
    target: torch.Tensor,
    initial_distance: torch.Tensor,
    episode: tuple[torch.Tensor, torch.Tensor, torch.Tensor],
) -> tuple[torch.Tensor, torch.Tensor]:
    """Both groups' observations, ``(b, 1, leader size)`` and ``(b, N, follower size)``.

    Args:
        config: the env's config.
        state: ``position (b, n, 2)`` m, ``heading (b, n)`` rad, ``speed (b, n)`` m/s,
            ``turn_rate (b, n)`` rad/s (the last applied), world frame, the leader first.
        senses: what the vehicles sense at this state.
        slots: ``(b, N, 2)`` the followers' slots, world frame, m.
        parent_index: ``(N,)`` each follower's parent (vehicle index), or ``(b, N)`` per env.
        max_turn_rate: ``(n,)`` each vehicle's turn-rate limit, rad/s.
        target: ``(2,)`` m; initial_distance: the leader's start distance to it, m.
        episode: ``slot_distance (b, N)`` m, ``half_width (b,)`` m and ``turn_range (b,)``
            rad/s of the leader, this episode.
    """
    pos, heading, speed, turn_rate = state
    distance, half_width, turn_range = episode
    b, idx = pos.shape[0], parent_index
    to_target = target - pos[:, :1]
    dx, dy = to_target[..., 0], to_target[..., 1]
    leader = observe(
        "leader",
        Sensed(
            config=config,
            obstacle_block=senses.obstacle_block[:, :1],
            target_distance=torch.addcmul(dx * dx, dy, dy).sqrt_() / initial_distance.expand(b, 1),
            target_bearing=torch.atan2(dy, dx) - heading[:, :1],
            half_width=half_width.view(b, 1),
            turn_range=turn_range.view(b, 1),
            turn_rate=turn_rate[:, :1],
        ),
    )
    turn_fraction = turn_rate / max_turn_rate  # (b, n), each vehicle's last omega / its limit
    error = slots - pos[:, 1:]
    forward, left = body_components(
        error[..., 0], error[..., 1], torch.cos(heading[:, 1:]), torch.sin(heading[:, 1:])
    )
    followers = observe(
        "followers",
        Sensed(
            config=config,
            obstacle_block=senses.obstacle_block[:, 1:],
            slot_forward=forward,
            slot_left=left,
            slot_distance=distance,
            relative_heading=of_vehicles(heading, idx) - heading[:, 1:],
            speed=speed[:, 1:],
            parent_speed=of_vehicles(speed, idx),
            parent_turn_fraction=of_vehicles(turn_fraction, idx),
            neighbour_block=neighbour_features(pos, heading, config, senses.pairwise),
            turn_fraction=turn_fraction[:, 1:],
        ),
    )
    return leader, followers


def markdown_table(group: str) -> str:
    """The docs' table of ``group``'s features (``docs/task.md``, *Observations*), in
    observation order; sizes for the default sensing (K = 4 obstacles, K' = 2 neighbours)."""
    sensing = Sensing()
    rows = ["| feature | numbers | present | what it holds |", "|---|---|---|---|"]
    for f in FEATURES:
        if f.group == group:
            present = f"`sensing.{f.switch}`" if f.switch else "always"
            rows.append(f"| `{f.name}` | {f.size(sensing)} | {present} | {f.doc} |")
    return "\n".join(rows) + "\n"


LAYOUT_OPTIONS: tuple[str, ...] = (
    "num_sensed_obstacles",
    "num_sensed_neighbours",
    *dict.fromkeys(f.switch.split()[0] for f in FEATURES if f.switch),
)
"""The :class:`~formation.config.Sensing` options that decide which features an observation
holds and their sizes (the others only scale them)."""
