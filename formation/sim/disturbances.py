"""What goes wrong in an episode (:class:`~formation.config.Disturbances`): followers that fail
and the re-parenting of their followers (:class:`Faults`), noisy sensing (:func:`perceived`,
with the training's fading noise of :func:`noise_std`) and late actuation
(:class:`ActuationDelay`).

Everything is batched over envs and vehicles; the only loops run over tree levels or delay
steps. Every random draw comes from the env's generator, and none is made while the
corresponding option is off, so an env without disturbances draws exactly what it drew before
they existed.
"""

from __future__ import annotations

import math

import torch

from formation.config import EnvConfig
from formation.sim.formations import level_offsets
from formation.sim.layouts import INACTIVE
from formation.tree import Formation

__all__ = [
    "Faults",
    "ActuationDelay",
    "noise_std",
    "perceived",
    "failed_discs",
    "failed_disc_radius",
    "ancestor_matrix",
]


def ancestor_matrix(parent_index: torch.Tensor, depth: int) -> torch.Tensor:
    """``(n, n)`` bool: ``[j, a]`` is true when vehicle ``a`` is a proper ancestor of vehicle
    ``j`` (vehicle indices, the leader 0; ``parent_index`` ``(N,)``: each follower's parent)."""
    n = parent_index.numel() + 1
    parent = torch.cat((parent_index.new_zeros(1), parent_index))  # the leader's: itself
    ancestors = torch.zeros(n, n, dtype=torch.bool, device=parent_index.device)
    up = torch.arange(n, device=parent_index.device)
    rows = torch.arange(1, n, device=parent_index.device)
    for _ in range(depth):  # one level up per pass, every vehicle at once
        up = parent[up]
        ancestors[rows, up[1:]] = True
    return ancestors


class Faults:
    """Which followers of every env have failed, and the tree and slots that remain.

    At each reset an env draws ``failures`` distinct followers and, for each, the step at which
    it fails (:class:`~formation.config.Disturbances`). From that step on the follower is
    frozen (the env holds its position and heading and sets its speed to zero), and every
    follower whose parent has failed follows its nearest surviving ancestor instead: the slot
    relative to that ancestor is the one it has in the episode's formation (the sum of the slot
    offsets along the tree path between them, in the ancestor's body frame), so a rigid
    formation keeps its shape.

    Attributes:
        failed: ``(B, n)`` bool, the vehicles out of the episode (the leader never).
        parents: ``(B, N)`` each follower's parent now, vehicle index.
        distance, bearing: ``(B, N)`` each follower's slot relative to that parent, m and rad.
    """

    STATE = ("failed", "parents", "fail_step", "fail_vehicle", "_offsets", "_distance")
    STATE += ("_bearing", "distance", "bearing")
    """The tensors that a checkpoint saves to continue the episodes (:mod:`~formation.sim.
    episode_state`)."""

    def __init__(self, formation: Formation, config: EnvConfig, num_envs: int, device) -> None:
        d = config.disturbances
        n_f = formation.num_followers
        if d.failures > n_f:
            raise ValueError(
                f"EnvConfig.disturbances.failures = {d.failures}, but the formation has only "
                f"{n_f} followers (the leader never fails)"
            )
        dt, limit = config.world.dt, config.world.max_steps
        self.first_step = math.ceil(d.failure_earliest_time / dt - 1e-9)
        self.last_step = math.floor(d.failure_latest_time / dt + 1e-9)
        if self.first_step < 1:
            raise ValueError(
                f"EnvConfig.disturbances.failure_earliest_time = {d.failure_earliest_time} s is "
                f"before the first step: it must be at least world.dt = {dt} s"
            )
        if self.last_step >= limit or self.last_step < self.first_step:
            raise ValueError(
                f"EnvConfig.disturbances: failures between {d.failure_earliest_time} and "
                f"{d.failure_latest_time} s need steps of dt = {dt} s in that window, all "
                f"before the episode's limit of {limit} steps ({limit * dt} s), so that every "
                f"drawn failure happens"
            )
        self.count, self.depth = d.failures, formation.depth
        self.static_parents = formation.parent_index.to(device)
        levels = torch.cat((torch.zeros(1, dtype=torch.long), formation.levels)).to(device)
        # [j, a]: a's level where a is a proper ancestor of j, else -1 (argmax: the nearest)
        anc = ancestor_matrix(self.static_parents, self.depth)
        self._ancestor_level = torch.where(anc[1:], levels, -1)
        b, n = num_envs, formation.num_vehicles
        self.failed = torch.zeros(b, n, dtype=torch.bool, device=device)
        self.parents = self.static_parents.expand(b, -1).clone()
        self.fail_step = torch.full((b, self.count), -1, dtype=torch.long, device=device)
        self.fail_vehicle = torch.zeros(b, self.count, dtype=torch.long, device=device)
        self._offsets = torch.zeros(b, n, 2, device=device)
        self._distance = torch.zeros(b, n_f, device=device)
        self._bearing = torch.zeros(b, n_f, device=device)
        self.distance, self.bearing = self._distance, self._bearing

    def reset(
        self,
        mask: torch.Tensor,
        distance: torch.Tensor,
        bearing: torch.Tensor,
        generator: torch.Generator,
    ) -> None:
        """New episodes for the envs in ``mask`` ``(B,)``, whose formation has slot distances and
        bearings ``(B, N)`` (m, rad): nothing failed, the formation's tree, new failures."""
        m = mask.view(-1, 1)
        self.failed = self.failed & ~m
        self.parents = torch.where(m, self.static_parents, self.parents)
        self._distance = torch.where(m, distance, self._distance)
        self._bearing = torch.where(m, bearing, self._bearing)
        # the envs that go on keep their re-parented slots
        self.distance = torch.where(m, distance, self.distance)
        self.bearing = torch.where(m, bearing, self.bearing)
        offsets = level_offsets(distance, bearing, self.static_parents, self.depth, 0.0)
        self._offsets = torch.where(m.unsqueeze(-1), offsets, self._offsets)
        k = int(mask.sum())
        if k == 0 or self.count == 0:
            return
        dev, n_f = mask.device, self.static_parents.numel()
        order = torch.rand(k, n_f, generator=generator, device=dev).argsort(dim=-1)
        steps = torch.randint(
            self.first_step, self.last_step + 1, (k, self.count), generator=generator, device=dev
        )
        self.fail_vehicle[mask] = order[:, : self.count] + 1
        self.fail_step[mask] = steps

    def step(self, step_count: torch.Tensor) -> torch.Tensor:
        """Fails the followers whose time has come, ``step_count`` ``(B,)`` being the steps
        taken before this one; returns :attr:`failed` ``(B, n)`` and updates the tree."""
        due = (self.fail_step == step_count.unsqueeze(-1)).unsqueeze(-1)  # (B, f, 1)
        n = self.failed.shape[1]
        hits = torch.nn.functional.one_hot(self.fail_vehicle, n).bool() & due
        self.failed = self.failed | hits.any(1)
        alive_level = self._ancestor_level.masked_fill(self.failed.unsqueeze(1), -1)  # (B, N, n)
        self.parents = alive_level.argmax(-1)
        moved = self.parents != self.static_parents
        rel = self._offsets[:, 1:] - self._offsets.gather(
            1, self.parents.unsqueeze(-1).expand(-1, -1, 2)
        )
        self.distance = torch.where(moved, torch.linalg.vector_norm(rel, dim=-1), self._distance)
        self.bearing = torch.where(moved, torch.atan2(rel[..., 1], rel[..., 0]), self._bearing)
        return self.failed


class ActuationDelay:
    """The controls chosen ``steps`` steps ago: :meth:`__call__` takes this step's ``(omega,
    accel)`` ``(B, n)`` each (rad/s, m/s^2) and returns the ones to apply; an env's first
    ``steps`` steps after a reset apply zero turn and zero acceleration."""

    STATE = ("_queue",)
    """The tensors that a checkpoint saves to continue the episodes."""

    def __init__(self, steps: int, num_envs: int, num_vehicles: int, device) -> None:
        self.steps = steps
        self._queue = torch.zeros(steps, 2, num_envs, num_vehicles, device=device)

    def reset(self, mask: torch.Tensor) -> None:
        """Empties the queue of the envs in ``mask`` ``(B,)``."""
        self._queue = self._queue.masked_fill(mask.view(1, 1, -1, 1), 0.0)

    def __call__(self, omega: torch.Tensor, accel: torch.Tensor):
        applied = self._queue[0]
        self._queue = torch.cat((self._queue[1:], torch.stack((omega, accel)).unsqueeze(0)))
        return applied[0], applied[1]


def noise_std(config: EnvConfig, steps: int) -> tuple[float, float]:
    """The standard deviations of the observations' position error (m) and heading error
    (rad) after ``steps`` steps of the env: ``disturbances``' noise plus ``randomization``'s
    training noise at its fade's share (full until ``training_noise_fade_start`` steps, zero
    from ``training_noise_fade_end``, linear between; no fade when that is 0).

    Example:
        >>> from formation.config import EnvConfig
        >>> fade = {"training_noise_fade_start": 50, "training_noise_fade_end": 80}
        >>> config = EnvConfig().replace(randomization={"training_position_noise": 0.5, **fade})
        >>> noise_std(config, 50), noise_std(config, 65), noise_std(config, 80)
        ((0.5, 0.0), (0.25, 0.0), (0.0, 0.0))
    """
    d, r = config.disturbances, config.randomization
    start, end = r.training_noise_fade_start, r.training_noise_fade_end
    share = 1.0 if end == 0 or steps <= start else max(0.0, (end - steps) / max(end - start, 1))
    return (
        d.position_noise + share * r.training_position_noise,
        d.heading_noise + share * r.training_heading_noise,
    )


def perceived(
    position: torch.Tensor,
    heading: torch.Tensor,
    std: tuple[float, float],
    generator: torch.Generator,
) -> tuple[torch.Tensor, torch.Tensor]:
    """``position`` ``(b, n, 2)`` (m) and ``heading`` ``(b, n)`` (rad) as the observations see
    them: plus independent Gaussian errors of standard deviation ``std`` (position per axis,
    m; heading, rad; :func:`noise_std`), where those are > 0."""
    if std[0] > 0:
        noise = torch.randn(position.shape, generator=generator, device=position.device)
        position = position + std[0] * noise
    if std[1] > 0:
        noise = torch.randn(heading.shape, generator=generator, device=heading.device)
        heading = heading + std[1] * noise
    return position, heading


def failed_disc_radius(config: EnvConfig) -> float:
    """The radius of the disc the others sense at a failed vehicle, m: the layouts' smallest
    (``obstacles.min_obstacle_radius``), at least the vehicle's own (``vehicles.vehicle_radius``).

    Example:
        >>> failed_disc_radius(EnvConfig())
        8.0
    """
    return max(config.obstacles.min_obstacle_radius, config.vehicles.vehicle_radius)


def failed_discs(
    obstacles: torch.Tensor,
    position: torch.Tensor,
    faults: Faults | None,
    config: EnvConfig,
    envs: torch.Tensor | None = None,
) -> torch.Tensor:
    """The discs the vehicles sense: ``obstacles`` ``(b, M, 3)`` and, with ``faults``, one more
    disc per vehicle, ``(b, M + n, 3)``: ``(x, y, r)`` at a failed vehicle's ``position``
    ``(b, n, 2)`` (m, world frame), inactive for the others. So the others sense a failed
    vehicle as an obstacle (and as a neighbour, as before), and a policy that learned to keep
    clear of discs keeps clear of it. ``r`` is :func:`failed_disc_radius`: the smallest disc of
    the layouts, not the vehicle's own 1 m, which no training layout holds (the contact is still
    the vehicles' discs touching). ``envs``: the indices of the envs ``obstacles`` and
    ``position`` belong to (default: all)."""
    if faults is None:
        return obstacles
    failed = faults.failed if envs is None else faults.failed[envs]
    radius = torch.full_like(position[..., :1], failed_disc_radius(config))
    inactive = position.new_tensor([INACTIVE, INACTIVE, 0.0])
    discs = torch.where(failed.unsqueeze(-1), torch.cat((position, radius), -1), inactive)
    return torch.cat((obstacles, discs), dim=1)
