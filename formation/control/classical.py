"""A classical (non-learned) baseline controller for :class:`formation.sim.env.FormationEnv`.

:class:`ClassicalController` is a batched TorchRL policy (a
:class:`~tensordict.nn.TensorDictModuleBase`): it reads the state keys of a FormationEnv
TensorDict and writes ``("leader", "action")`` and ``("followers", "action")``. Every vehicle of
every environment is computed at once: environments, vehicles, obstacles, candidate headings and
path samples are tensor dimensions; the control computation has no Python loop.

Unlike the learned policies, which only sense the nearest obstacles within ``sensing_range``,
this controller **has a map**: it reads every obstacle disc of every environment from the env
(``env.obstacles``, ``(B, M, 3)``) at every call, so it also sees the layouts that the env draws
on reset. It is also not distributed: each vehicle's law uses its own and its parent's state,
the leader's last turn rate and the neighbours' positions.

- Leader (navigation, :mod:`formation.control.leader`): pure pursuit of the target through the
  free-heading search (:mod:`formation.control.free_heading`), with a clearance for the
  formation's half-width and a turn capped to what the followers can follow.
- Followers (formation keeping, :mod:`formation.control.followers`): virtual-target tracking of
  the slot with feed-forward of the leader's turn, neighbour repulsion and the same search
  against obstacles.

Its gains are constants of those modules, tuned for the task of ``docs/task.md``.
"""

from __future__ import annotations

import torch
from tensordict import TensorDictBase
from tensordict.nn import TensorDictModuleBase

from formation.config import EnvConfig
from formation.control.followers import FollowerLaw
from formation.control.leader import LeaderLaw
from formation.sim.features import feature_slice

__all__ = ["ClassicalController", "PARENT_TURN_INDEX"]

PARENT_TURN_INDEX = feature_slice(EnvConfig(), "followers", "parent_turn_rate").start
"""Index, in a follower's observation, of its parent's last turn rate / the parent's limit
(``docs/task.md``, *Observations*)."""


class ClassicalController(TensorDictModuleBase):
    """A batched classical leader–follower controller, usable as a TorchRL policy.

    The control laws are described in the module docstring; units: m, s, rad (rad/s, m/s,
    m/s^2).

    Args:
        env: the :class:`~formation.sim.env.FormationEnv` it drives: its formation, config and
            target are used, and its obstacle map ``env.obstacles`` ``(B, M, 3)`` is read at
            every call (the controller has a map). The module is moved to the env's device.

    Attributes:
        leader: the leader's law (:class:`~formation.control.leader.LeaderLaw`).
        followers: the followers' law (:class:`~formation.control.followers.FollowerLaw`).

    In keys: ``(group, key)`` for group ``"leader"``, ``"followers"`` and key ``"position"``
    ``[B, n, 2]`` (world frame, m), ``"heading"`` ``[B, n, 1]`` (rad), ``"speed"`` ``[B, n, 1]``
    (m/s); ``("followers", "slot")`` ``[B, N, 2]`` (world frame, m); ``("followers",
    "observation")`` (the leader's last turn rate, at index ``PARENT_TURN_INDEX`` of its
    followers'). Out keys: ``("leader", "action")`` ``[B, 1, 1]`` = omega / the env's leader
    turn range and ``("followers", "action")`` ``[B, N, 2]`` = (omega / follower_max_turn_rate,
    a / follower_max_accel), all in [-1, 1]. The module keeps no state between calls.

    Example:
        >>> from formation.sim.env import FormationEnv
        >>> from formation.sim.events import Event
        >>> env = FormationEnv("paper-3", num_envs=2, obstacles=[(0.0, 0.0, 15.0)], seed=0)
        >>> policy = ClassicalController(env)
        >>> td = env.rollout(200, policy, break_when_any_done=True)
        >>> actions = td["followers", "action"]
        >>> actions.shape[-1], bool(actions.abs().max() <= 1)
        (2, True)
        >>> bool((td["next", "event"][:, -1] == Event.GOAL).all())  # every leader reached it
        True
    """

    def __init__(self, env) -> None:
        super().__init__()
        self.formation, self.config = env.formation, env.config
        # A closure, not an attribute: the env (an nn.Module) must not become a submodule.
        self._obstacles = lambda: env.obstacles
        faults = env.config.disturbances.failures > 0
        self._parents = env.episode_parents if faults else None
        self._failed = (lambda: env.failed) if faults else None
        self.in_keys = [
            (group, key)
            for group in ("leader", "followers")
            for key in ("position", "heading", "speed")
        ] + [("followers", "slot"), ("followers", "observation")]
        self.out_keys = [("leader", "action"), ("followers", "action")]
        self.leader = LeaderLaw(self.formation, self.config)
        self.followers = FollowerLaw(self.formation, self.config)
        # a follower of the leader: its observation carries the leader's last turn rate
        self._leader_child = int((self.formation.parent_index == 0).int().argmax())
        self.to(env.device)

    def _state(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, ...]:
        """``(position (B, n, 2), heading (B, n), speed (B, n), obstacles (B, M, 3),
        leader_turn (B, 1))`` from an env's output: every vehicle, the leader first, world
        frame, m, rad, m/s; the leader's last turn rate, rad/s."""

        def both(key: str) -> torch.Tensor:
            return torch.cat(
                (tensordict.get(("leader", key)), tensordict.get(("followers", key))), dim=-2
            )

        position = both("position")
        heading, speed = both("heading")[..., 0], both("speed")[..., 0]
        obstacles = self._obstacles().to(position)
        child = self._leader_child
        frac = tensordict.get(("followers", "observation"))[:, child : child + 1, PARENT_TURN_INDEX]
        leader_turn = frac * frac.new_tensor(self.config.vehicles.leader_max_turn_rate)
        return position, heading, speed, obstacles, leader_turn

    def follower_actions(
        self,
        tensordict: TensorDictBase,
        state: tuple[torch.Tensor, ...] | None = None,
        envs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """The followers' actions, ``(B, N, 2)`` = (omega / follower_max_turn_rate, a /
        follower_max_accel) in [-1, 1], from an env's output (``state``: its :meth:`_state`, if
        already read; ``envs``: ``(R,)`` indices of the only envs to compute, ``(R, N, 2)``)."""
        vehicles = self.config.vehicles
        state = state if state is not None else self._state(tensordict)
        slot = tensordict.get(("followers", "slot"))
        parents = failed = None
        if self._parents is not None:
            parents, failed = self._parents(), self._failed()
        if envs is not None:
            state = tuple(s[envs] for s in state)
            slot = slot[envs]
            parents, failed = (None, None) if parents is None else (parents[envs], failed[envs])
        position, heading, speed, obstacles, leader_turn = state
        # the formation turns as a rigid body at the leader's turn rate, within its soft limit
        limit = self.leader.turn_limit
        omega, accel = self.followers.controls(
            position,
            heading,
            speed,
            slot,
            leader_turn.clamp(-limit, limit),
            obstacles,
            parents,
            failed,
        )
        return torch.stack(
            (omega / vehicles.follower_max_turn_rate, accel / vehicles.follower_max_accel), dim=-1
        ).clamp(-1, 1)

    def forward(self, tensordict: TensorDictBase) -> TensorDictBase:
        state = self._state(tensordict)
        position, heading, _, obstacles, leader_turn = state
        omega = self.leader.turn_rate(position[:, :1], heading[:, :1], obstacles, leader_turn)
        action = (omega / self.leader.action_scale).clamp(-1, 1).unsqueeze(-1)
        tensordict.set(("leader", "action"), action)
        tensordict.set(("followers", "action"), self.follower_actions(tensordict, state))
        return tensordict
