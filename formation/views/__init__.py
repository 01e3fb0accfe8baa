"""Standard-API views of :class:`~formation.sim.env.FormationEnv`: PettingZoo and Gymnasium.

Every view drives the *same* batched simulator (a :class:`~formation.sim.env.FormationEnv` held as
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

import importlib

import numpy as np
import torch

from formation.sim.features import position_bound, raw_bounds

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
    if name in _LAZY:  # PettingZoo and Gymnasium load only with the view that needs them
        return getattr(importlib.import_module(_LAZY[name]), name)
    raise AttributeError(f"module 'formation.views' has no attribute {name!r}")


def _widen(low: list[float], high: list[float]) -> tuple[np.ndarray, np.ndarray]:
    lo = np.asarray(low, dtype=np.float64)
    hi = np.asarray(high, dtype=np.float64)
    lo = lo - _MARGIN * (1.0 + np.abs(lo))
    hi = hi + _MARGIN * (1.0 + np.abs(hi))
    return lo.astype(np.float32), hi.astype(np.float32)


def observation_bounds(env, group: str) -> tuple[np.ndarray, np.ndarray]:
    """Per-component bounds ``(low, high)`` (float32) that every observation of ``group`` obeys.

    They are derived from the env's geometry and config by each declared feature
    (:func:`formation.sim.features.raw_bounds`), not guessed: most components are within about
    [-1, 1] (docs/task.md, *Observations*), but a follower's slot error / d is not bounded by 1
    (a follower can fall far behind its slot), so its bound is the map's extent over the
    smallest slot distance. Every follower gets the same bounds, so that all followers share
    one space. Widened by a small margin against float rounding.

    Args:
        env: a :class:`~formation.sim.env.FormationEnv`.
        group: ``"leader"`` or ``"followers"``.
    """
    return _widen(*raw_bounds(env, group))


STATE_FEATURES = 5
"""Per vehicle in :func:`state_vector`: x / L, y / L, cos(heading), sin(heading), speed / v_top,
with ``L = map_half_size`` and ``v_top`` the largest speed any vehicle can have."""


def state_bounds(env) -> tuple[np.ndarray, np.ndarray]:
    """Bounds of :func:`state_vector`, ``(n * STATE_FEATURES,)`` float32 each."""
    cfg = env.config
    p = position_bound(env) / cfg.world.map_half_size
    s_lo = min(cfg.vehicles.leader_speed, cfg.vehicles.follower_min_speed)
    s_hi = max(cfg.vehicles.leader_speed, cfg.vehicles.follower_max_speed)
    low = [-p, -p, -1.0, -1.0, s_lo / s_hi] * env.num_vehicles
    high = [p, p, 1.0, 1.0, 1.0] * env.num_vehicles
    return _widen(low, high)


def state_vector(env, index: int | slice = 0) -> np.ndarray:
    """The global state of formation ``index`` (the leader first, then the followers), a fresh
    float32 array ``(n * STATE_FEATURES,)`` (or ``(B, ...)`` for a slice): see
    :data:`STATE_FEATURES`."""
    cfg = env.config
    s_hi = max(cfg.vehicles.leader_speed, cfg.vehicles.follower_max_speed)
    h = env.heading[index]
    feats = torch.stack(
        (
            env.position[index][..., 0] / cfg.world.map_half_size,
            env.position[index][..., 1] / cfg.world.map_half_size,
            torch.cos(h),
            torch.sin(h),
            env.speed[index] / s_hi,
        ),
        dim=-1,
    )
    return feats.flatten(-2).detach().cpu().numpy().astype(np.float32, copy=True)
