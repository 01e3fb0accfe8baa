"""Checks of the fields of :mod:`formation.config`'s groups (types, finiteness, ranges, each
error naming ``EnvConfig.<group>.<field>``), and the options of 0.1 that were removed."""

from __future__ import annotations

import dataclasses
import math
from typing import Any

__all__ = ["check_types", "check", "at_least_zero", "finite_pair", "REMOVED_OPTIONS", "add_change"]


def check_types(group: object) -> None:
    """Raises ``TypeError`` naming the field whose value has the wrong type."""
    name = type(group).__name__.lower()
    for f in dataclasses.fields(group):
        value = getattr(group, f.name)
        if f.type == "float" and (isinstance(value, bool) or not isinstance(value, int | float)):
            raise TypeError(f"EnvConfig.{name}.{f.name} must be a number, got {value!r}")
        if f.type == "float" and not math.isfinite(value):
            raise ValueError(f"EnvConfig.{name}.{f.name} must be finite, got {value!r}")
        if f.type == "int" and (isinstance(value, bool) or not isinstance(value, int)):
            raise TypeError(f"EnvConfig.{name}.{f.name} must be an integer, got {value!r}")
        if f.type == "bool" and not isinstance(value, bool):
            raise TypeError(f"EnvConfig.{name}.{f.name} must be true or false, got {value!r}")


def check(group: object, checks: list[tuple[bool, str]]) -> None:
    """Raises ``ValueError`` with the message of the first check that is false."""
    for ok, message in checks:
        if not ok:
            raise ValueError(f"EnvConfig.{type(group).__name__.lower()}: {message}")


def at_least_zero(group: object, names: str) -> list[tuple[bool, str]]:
    """The checks (for :func:`check`) that each field of the space-separated ``names`` is >= 0."""
    return [(getattr(group, n) >= 0, f"{n} must be >= 0") for n in names.split()]


def finite_pair(name: str, value: object) -> tuple[float, float]:
    """``value`` as a pair of finite floats; ``TypeError`` naming ``EnvConfig.world.<name>``."""
    try:
        pair = tuple(float(v) for v in value)  # type: ignore[union-attr]
    except (TypeError, ValueError):
        pair = ()
    if len(pair) != 2 or not all(math.isfinite(v) for v in pair):
        raise TypeError(f"EnvConfig.world.{name} must be a finite pair (x, y), got {value!r}")
    return pair  # type: ignore[return-value]


_OFF_FALSE = (
    "leader_turn_range_clips leader_sees_radius follower_sees_slot_velocity "
    "follower_slot_push_across follower_sees_walls leader_turn_change_per_range"
)
_OFF_ZERO = (
    "leader_slot_accel follower_parent_turn_speed slot_error_wide_scale slot_velocity_swing_cap "
    "follower_slot_clearance follower_near_field_scale leader_steering_weight leader_turn_weight "
    "leader_formation_weight follower_clearance_weight"
)
REMOVED_OPTIONS: dict[str, Any] = {
    **dict.fromkeys(_OFF_FALSE.split(), False),
    **dict.fromkeys(_OFF_ZERO.split(), 0.0),
    "extra_training_obstacles": 0,
    "follower_only_on_paths": 0,
    "follower_clearance_distance": 10.0,
}
"""Options of formation 0.1 that lost their experiments (``docs/experiments``), with the value
that meant 'off'. A flat config of 0.1 (a checkpoint's) that leaves them off loads; one that
sets any is refused with its name."""


def add_change(
    per_group: dict[str, dict[str, Any]], groups: dict[str, type], group: str, key: str, value: Any
) -> None:
    """Adds ``value`` for ``group.key`` to ``per_group`` (``EnvConfig.replace``'s changes by
    group; ``groups``: the group classes by name), a float field's integer as a float.
    ``TypeError`` for an unknown key or one given twice; a removed option at its off value is
    dropped."""
    names = {f.name: f for f in dataclasses.fields(groups[group])}
    if key not in names:
        if key in REMOVED_OPTIONS and value == REMOVED_OPTIONS[key]:
            return
        raise TypeError(
            f"unknown EnvConfig key {group}.{key}; {group} keys: {', '.join(sorted(names))}"
        )
    if key in per_group[group]:
        raise TypeError(f"EnvConfig key {group}.{key} given twice")
    if names[key].type == "float" and isinstance(value, int) and not isinstance(value, bool):
        value = float(value)
    per_group[group][key] = value
