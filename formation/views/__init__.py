"""Standard-API views of :class:`~formation.env.FormationEnv`: PettingZoo and Gymnasium.

Every view drives the *same* batched simulator (a :class:`~formation.env.FormationEnv` held as
``view.sim``), not a reimplementation, so a view and the native env given the same seed and the
same actions produce the same numbers.

- :class:`formation.views.pettingzoo.FormationParallelEnv` (``parallel_env(...)``): a PettingZoo
  ``ParallelEnv`` with agents ``leader_0``, ``follower_0`` ... ``follower_{N-1}`` (follower ``i``
  is the env's ``followers`` group entry ``i``). ``torchrl.envs.PettingZooWrapper`` turns it into
  groups ``leader`` and ``follower``.
- :mod:`formation.views.gymnasium`: single-agent Gymnasium tasks, registered on import::

      import gymnasium as gym
      import formation.views.gymnasium  # registers the ids below

      env = gym.make("formation/FollowerTracking-v0")   # one follower, leader scripted
      env = gym.make("formation/LeaderNavigation-v0")   # the leader, followers scripted
      envs = gym.make_vec("formation/FollowerTracking-v0", num_envs=64)  # one batched simulator

The helpers here (observation and state bounds) are shared by both views. Importing this package
imports neither PettingZoo nor Gymnasium; the classes below are loaded on first access.
"""

from __future__ import annotations

import math

import numpy as np

__all__ = [
    "observation_bounds",
    "state_bounds",
    "state_vector",
    "FormationParallelEnv",
    "parallel_env",
    "FormationGymEnv",
    "FollowerTrackingEnv",
    "LeaderNavigationEnv",
    "FormationVectorEnv",
    "FollowerTrackingVectorEnv",
    "LeaderNavigationVectorEnv",
]

_LAZY = {
    "FormationParallelEnv": "formation.views.pettingzoo",
    "parallel_env": "formation.views.pettingzoo",
    "FormationGymEnv": "formation.views.gymnasium",
    "FollowerTrackingEnv": "formation.views.gymnasium",
    "LeaderNavigationEnv": "formation.views.gymnasium",
    "FormationVectorEnv": "formation.views.gymnasium",
    "FollowerTrackingVectorEnv": "formation.views.gymnasium",
    "LeaderNavigationVectorEnv": "formation.views.gymnasium",
}

_MARGIN = 1e-3  # bounds are widened by this (relative + absolute) against float rounding


def __getattr__(name: str):
    if name in _LAZY:
        import importlib

        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'formation.views' has no attribute {name!r}")


def _position_bound(env) -> float:
    """Largest ``|x|`` or ``|y|`` any vehicle can report, m.

    A vehicle leaves the map (and ends the episode) as soon as its disc crosses the border, so
    the furthest it is ever observed is one step of the fastest vehicle beyond the border.
    """
    cfg = env.config
    top_speed = max(cfg.leader_speed, cfg.follower_max_speed)
    return cfg.map_half_size + top_speed * cfg.dt


def _max_obstacle_radius(env) -> float:
    radius = float(env.obstacles[..., 2].max()) if env.obstacles.numel() else 0.0
    return max(float(env.config.max_obstacle_radius), radius)


def _obstacle_block(env) -> tuple[list[float], list[float]]:
    rng = env.config.sensing_range
    big = _max_obstacle_radius(env) / rng
    centre = 1.0 + big  # centre distance < range + radius
    k = env.config.num_sensed_obstacles
    # feature by feature (forward, left, surface, radius), K each; inside a disc the surface
    # distance is >= -radius; the empty entry is (0, 0, 1, 0)
    low = [-centre] * k + [-centre] * k + [-big] * k + [0.0] * k
    high = [centre] * k + [centre] * k + [1.0] * k + [big] * k
    return low, high


def _widen(low: list[float], high: list[float]) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    lo = lo - _MARGIN * (1.0 + np.abs(lo))
    hi = hi + _MARGIN * (1.0 + np.abs(hi))
    return lo.astype(np.float32), hi.astype(np.float32)


def observation_bounds(env, group: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-component bounds ``(low, high)`` (float32) that every observation of ``group`` obeys.

    They are derived from the env's geometry and config, not guessed: most components are within
    about [-1, 1] (SPEC.md §5), but a follower's slot error / d is not bounded by 1 (a follower
    can fall far behind its slot), so its bound is the map's extent over the smallest slot
    distance (37.8 for the paper's formations). Every follower gets the same bounds (the
    smallest slot distance), so that all followers share one space.

    Args:
        env: a :class:`~formation.env.FormationEnv`.
        group: ``"leader"`` or ``"followers"``.
    """
    cfg = env.config
    p = _position_bound(env)
    obs_lo, obs_hi = _obstacle_block(env)
    if group == "leader":
        target = float(np.linalg.norm(np.asarray(cfg.target, dtype=np.float64)))
        far = (target + math.sqrt(2.0) * p) / float(env.initial_distance)
        low = [0.0, -1.0, -1.0, *obs_lo]
        high = [far, 1.0, 1.0, *obs_hi]
        if cfg.leader_sees_half_width:
            low.append(0.0)
            high.append(float(env.half_width) * cfg.formation_scale_max / cfg.sensing_range + 1.0)
        if cfg.leader_sees_radius:
            low.append(0.0)
            high.append(float(env.radius) * cfg.formation_scale_max / cfg.sensing_range + 1.0)
        if cfg.leader_sees_turn_range:  # the range / leader_max_turn_rate
            low.append(0.0)
            high.append(1.0)
        if cfg.leader_sees_turn_rate:  # omega / its range; omega never leaves the range
            low.append(-1.0)
            high.append(1.0)
    elif group == "followers":
        d_min = float(env.slot_distance.min()) * cfg.formation_scale_min
        err = 2.0 * math.sqrt(2.0) * p / d_min + 1.0  # |p* - p| <= |p_parent - p| + d
        if cfg.follower_slot_clearance > 0:  # a pushed slot moves at most 2 (r + gap) from p*
            radius = max(cfg.max_obstacle_radius, float(env.obstacles[..., 2].max()))
            push = radius + cfg.vehicle_radius + cfg.follower_slot_clearance
            err += 2.0 * push / d_min
        vmax = cfg.follower_max_speed
        s_lo = min(cfg.leader_speed, cfg.follower_min_speed)
        s_hi = max(cfg.leader_speed, cfg.follower_max_speed)
        dv = (s_hi - s_lo) / vmax
        k = cfg.num_sensed_neighbours
        low = [-err, -err, -1.0, -1.0, -dv, cfg.follower_min_speed / vmax, -1.0, *obs_lo]
        high = [err, err, 1.0, 1.0, dv, 1.0, 1.0, *obs_hi]
        low += [-1.0] * (2 * k) + [0.0] * k  # forward, left, distance; K each
        high += [1.0] * (3 * k)
        if cfg.slot_error_scale > 0:  # tanh of the slot error in the body frame
            low += [-1.0, -1.0]
            high += [1.0, 1.0]
        if cfg.follower_sees_walls:  # (forward, left) x 2 edges, then 2 distances
            beyond = (p - cfg.map_half_size) / cfg.sensing_range  # one step out of the map
            low += [-1.0] * 4 + [-beyond] * 2
            high += [1.0] * 4 + [1.0] * 2
        if cfg.follower_sees_turn_rate:  # omega / follower_max_turn_rate; omega is clipped
            low += [-1.0]
            high += [1.0]
        if cfg.follower_near_field_scale > 0:  # exp(-gap / scale), K obstacles and K' vehicles
            low += [0.0] * (cfg.num_sensed_obstacles + k)
            high += [1.0] * (cfg.num_sensed_obstacles + k)
        if cfg.slot_error_wide_scale > 0:  # tanh of the slot error at the wide scale
            low += [-1.0, -1.0]
            high += [1.0, 1.0]
        if cfg.follower_sees_slot_velocity:  # (v_slot - v) / vmax, |v_slot| <= v + omega d
            d_max = float(env.slot_distance.max()) * cfg.formation_scale_max
            turn = max(cfg.leader_max_turn_rate, cfg.follower_max_turn_rate)
            rel = (2.0 * s_hi + turn * d_max) / vmax
            low += [-rel, -rel]
            high += [rel, rel]
    else:
        raise ValueError(f"group must be 'leader' or 'followers', got {group!r}")
    size = env.observation_spec[group, "observation"].shape[-1]
    if len(low) != size:  # pragma: no cover - a new observation component was added
        raise RuntimeError(
            f"observation_bounds knows {len(low)} {group} components, the env has {size}; "
            "update formation/views/__init__.py"
        )
    return _widen(low, high)


STATE_FEATURES = 5
"""Per vehicle in :func:`state_vector`: x / L, y / L, cos(heading), sin(heading), speed / v_top,
with ``L = map_half_size`` and ``v_top`` the largest speed any vehicle can have."""


def state_bounds(env) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of :func:`state_vector`, ``(n * STATE_FEATURES,)`` float32 each."""
    cfg = env.config
    p = _position_bound(env) / cfg.map_half_size
    s_lo = min(cfg.leader_speed, cfg.follower_min_speed)
    s_hi = max(cfg.leader_speed, cfg.follower_max_speed)
    low = [-p, -p, -1.0, -1.0, s_lo / s_hi] * env.num_vehicles
    high = [p, p, 1.0, 1.0, 1.0] * env.num_vehicles
    return _widen(low, high)


def state_vector(env, index: int | slice = 0) -> np.ndarray:
    """The global state of formation ``index`` (the leader first, then the followers), a fresh
    float32 array ``(n * STATE_FEATURES,)`` (or ``(B, ...)`` for a slice): see
    :data:`STATE_FEATURES`."""
    import torch

    cfg = env.config
    s_hi = max(cfg.leader_speed, cfg.follower_max_speed)
    h = env.heading[index]
    feats = torch.stack(
        (
            env.position[index][..., 0] / cfg.map_half_size,
            env.position[index][..., 1] / cfg.map_half_size,
            torch.cos(h),
            torch.sin(h),
            env.speed[index] / s_hi,
        ),
        dim=-1,
    )
    return feats.flatten(-2).detach().cpu().numpy().astype(np.float32, copy=True)
