"""The actions a :class:`~formation.sim.env.FormationEnv` is stepped with: their checks and
the physical controls they give."""

from __future__ import annotations

import torch

__all__ = ["check_actions", "controls_of"]


def check_actions(
    a_l: torch.Tensor | None, a_f: torch.Tensor | None, num_envs: int, num_followers: int
) -> None:
    """Raises a clear error, naming the group, for a missing action, a wrong shape or a
    non-finite value (``ValueError``) or a non-float dtype (``TypeError``); ``a_l``: the
    leader's ``(num_envs, 1, 1)``, ``a_f``: the followers' ``(num_envs, N, 2)``."""
    for name, a, width in (("leader", a_l, 1), ("followers", a_f, 2)):
        expected = (num_envs, 1 if name == "leader" else num_followers, width)
        what = "omega" if width == 1 else "omega, a"
        if a is None:
            raise ValueError(
                f"the input has no ({name!r}, 'action'): expected a tensor of shape "
                f"{expected} (num_envs, vehicles, {what})"
            )
        if not isinstance(a, torch.Tensor) or not a.is_floating_point():
            dtype = getattr(a, "dtype", type(a).__name__)
            raise TypeError(f"({name!r}, 'action') must be a floating-point tensor, got {dtype}")
        if tuple(a.shape) != expected:
            raise ValueError(
                f"({name!r}, 'action') must have shape {expected} (num_envs, vehicles, "
                f"{what}), got {tuple(a.shape)}"
            )
        if a.numel() and not torch.isfinite(a.abs().amax()):  # amax propagates NaN
            raise ValueError(f"({name!r}, 'action') contains NaN or infinite values")


def controls_of(
    turn: torch.Tensor, accel: torch.Tensor, turn_range: torch.Tensor, max_accel: float
) -> tuple[torch.Tensor, torch.Tensor]:
    """The physical controls of actions.

    Args:
        turn: ``(B, n, *k)`` every vehicle's turn action (the leader first) and ``accel``
            ``(B, N, *k)`` the followers' accelerations, each clamped to [-1, 1]; ``*k``: any
            trailing dims, e.g. candidate actions.
        turn_range: ``(B, n)`` each vehicle's largest turn rate in this episode, rad/s.
        max_accel: the followers' largest acceleration, m/s^2.

    Returns:
        ``(omega, accel)``, ``(B, n, *k)`` each: turn rates (rad/s) and accelerations (m/s^2;
        0 for the leader).
    """
    tail = (1,) * (turn.ndim - 2)
    omega = turn.clamp(-1.0, 1.0) * turn_range.view(*turn_range.shape, *tail)
    accel = torch.cat((torch.zeros_like(accel[:, :1]), accel.clamp(-1.0, 1.0)), dim=1)
    return omega, accel * max_accel
