"""FormationEnv: a batched TorchRL environment of leader–follower UGV formations.

The state lives in tensors on the env; the physics is in :mod:`formation.sim.dynamics`, the
episode's formation in :mod:`formation.sim.formations`, layouts in :mod:`formation.sim.layouts`,
sensing in :mod:`formation.sim.sensing`, collisions in :mod:`formation.sim.collisions`, the
observation features in :mod:`formation.sim.features` and the reward terms in
:mod:`formation.sim.rewards`. Every formation of the batch is stepped at once; vehicles and
environments are tensor dimensions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence

import torch
from tensordict import TensorDictBase
from torchrl.envs import EnvBase

from formation.config import EnvConfig
from formation.sim.actions import check_actions, controls_of
from formation.sim.collisions import step_events
from formation.sim.disturbances import ActuationDelay, Faults, failed_discs, noise_std, perceived
from formation.sim.dynamics import leader_turn_range, unicycle_step
from formation.sim.features import observations
from formation.sim.formations import draw_formations, slot_positions, start_positions
from formation.sim.geometry import of_vehicles, planar_norm
from formation.sim.layouts import (
    clear_starts,
    explicit_layout,
    fixed_layouts,
    leader_blind,
    sample_layouts,
)
from formation.sim.neighbours import use_grid
from formation.sim.outputs import pack
from formation.sim.rewards import RewardInputs, reward_terms, turn_changes
from formation.sim.sensing import Senses, obstacle_offsets, pairwise_offsets, sense_obstacles
from formation.sim.specs import make_specs
from formation.tree import Formation, as_formation

__all__ = ["FormationEnv"]


class FormationEnv(EnvBase):
    """Leader–follower formations of unicycle UGVs (``docs/task.md``), ``batch_size=[num_envs]``.

    Groups ``"leader"`` (1 vehicle) and ``"followers"`` (``N = num_vehicles - 1``, in the
    formation's order) are sub-TensorDicts of batch shape ``[num_envs, n]`` with
    ``observation``, ``action`` (leader omega, followers (omega, a), in [-1, 1]), ``reward``,
    ``reward_terms``, ``done``/``terminated``/``truncated``, the state ``position`` (world
    frame, m), ``heading`` (rad), ``speed`` (m/s) and ``event`` (an
    :class:`~formation.sim.events.Event`); followers also ``slot`` (world frame, m) and
    ``slot_error`` (m). The root holds the env's flags, ``event`` (what ended the episode) and
    ``step_count``. ``docs/api.md`` lists every key with its shape.

    A vehicle is ``terminated`` only by its own event; every other vehicle of an episode that
    ended is ``truncated``. All vehicles of a formation reset together. ``env.obstacles``
    ``(num_envs, M, 3)`` holds the current discs ``(x, y, r)``, world frame, m; with
    ``randomization.follower_only_obstacles = k`` its last k discs are sensed and paid for by
    the followers only, and end nothing. ``env.steps_taken`` counts its steps since it was built
    (what the training noise fades by, ``formation.sim.disturbances.noise_std``).

    Args:
        formation: a :class:`~formation.tree.Formation`, a preset name (``"paper-9"``) or a
            formation file path.
        num_envs: number of formations stepped at once.
        obstacles: ``None`` for a random layout per episode; ``"bank"`` for the evaluation bank
            (env ``i`` always gets bank layout ``(bank_offset + i) % size``); ``"validation"``
            for as many other fixed layouts, for model selection
            (:func:`~formation.sim.layouts.validation_bank`); a list of discs ``(x, y, radius)``
            used by every env (``[]``: an empty map); or a tensor ``(num_envs, M, 3)`` of per-env
            layouts.
        seed: seeds the env's own generator (the global RNG is never touched).
        config: an :class:`~formation.config.EnvConfig` or its nested mapping (default: the
            task of ``docs/task.md``).
        device: torch device.
        bank_offset: first bank layout, with ``obstacles="bank"``.
        validate_actions: check action shapes, dtypes and NaNs at every step (a clear error
            instead of a silent wrong result); costs one host sync per step.
        **overrides: changes to ``config``, as :meth:`EnvConfig.replace` takes them
            (``max_steps=200``, ``world={"dt": 0.25}``).

    Example:
        >>> env = FormationEnv("paper-3", num_envs=8, obstacles=[(0.0, 0.0, 15.0)], seed=0)
        >>> td = env.rand_step(env.reset())
        >>> td["next", "followers", "observation"].shape
        torch.Size([8, 2, 29])
    """

    def __init__(
        self,
        formation: Formation | str = "paper-3",
        num_envs: int = 1,
        obstacles: None | str | Sequence[Sequence[float]] | torch.Tensor = None,
        seed: int | None = 0,
        config: EnvConfig | Mapping | None = None,
        device: torch.device | str = "cpu",
        bank_offset: int = 0,
        validate_actions: bool = True,
        **overrides,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if config is None:
            config = EnvConfig()
        elif isinstance(config, Mapping):
            config = EnvConfig.from_dict(config)
        elif not isinstance(config, EnvConfig):
            raise TypeError(f"config must be an EnvConfig or a mapping, got {config!r}")
        if overrides:
            config = config.replace(**overrides)
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.config = config
        self.formation = as_formation(formation)
        self.validate_actions = validate_actions
        self.num_envs = num_envs
        self.num_vehicles = self.formation.num_vehicles
        self.num_followers = self.formation.num_followers
        self._setup_geometry()
        self._setup_obstacles(obstacles, bank_offset)
        make_specs(self)
        self._gen = torch.Generator(device=self.device)
        self._allocate_state()
        self.set_seed(0 if seed is None else seed)

    # ------------------------------------------------------------------ public state
    @property
    def generator(self) -> torch.Generator:
        """The env's own generator: every random draw of the env comes from it (its state is
        what a checkpoint saves to resume the same stream)."""
        return self._gen

    @property
    def turn_range(self) -> torch.Tensor:
        """``(B, n)`` every vehicle's largest turn rate in the current episodes, rad/s (the
        leader's may shrink with its formation's radius)."""
        return self._turn_range

    @property
    def leader_blind_discs(self) -> torch.Tensor | None:
        """``(1, n, M)`` bool: the discs of ``obstacles`` each vehicle neither senses nor hits
        (the follower-only discs, for the leader), or ``None`` where every vehicle senses all."""
        return self._leader_blind

    def episode_parents(self) -> torch.Tensor:
        """Each follower's parent now in every env, ``(B, N)`` vehicle indices (0: the leader,
        ``j``: follower ``j - 1``): the formation's, or after failures the nearest surviving
        ancestor (``config.disturbances``)."""
        return self._tree()[0].expand(self.num_envs, -1).clone()

    @property
    def failed(self) -> torch.Tensor:
        """``(B, n)`` bool: the vehicles that have failed in the current episodes (frozen where
        they stopped; ``config.disturbances.failures``)."""
        if self._faults is not None:
            return self._faults.failed
        return torch.zeros(
            self.batch_size + (self.num_vehicles,), dtype=torch.bool, device=self.device
        )

    def _tree(self) -> tuple[torch.Tensor, torch.Tensor, torch.Tensor]:
        """Each follower's parent ``(N,)`` or, with failures, ``(B, N)``, and its slot distance
        and bearing ``(B, N)`` (m, rad) relative to that parent, now."""
        if self._faults is None:
            return self.parent_index, self._slot_distance, self._slot_bearing
        return self._faults.parents, self._faults.distance, self._faults.bearing

    # ------------------------------------------------------------------ setup
    def _setup_geometry(self) -> None:
        cfg, dev, b, n = self.config, self.device, self.num_envs, self.num_vehicles
        self.starts = start_positions(self.formation, cfg).to(dev)  # (n, 2) world frame
        self.target = torch.tensor(cfg.world.target, device=dev)
        self.initial_distance = torch.linalg.vector_norm(self.target - self.starts[0])
        self.parent_index = self.formation.parent_index.to(dev)
        self.slot_distance = self.formation.distances.to(dev)
        self.slot_bearing = self.formation.bearings.to(dev)
        self.half_width = torch.tensor(self.formation.half_width(), device=dev)
        self.radius = torch.tensor(self.formation.radius(), device=dev)
        # This episode's geometry per env (drawn with randomisation): (B, N), (B,), (B, n, 2)
        self._slot_distance = self.slot_distance.expand(b, -1)
        self._slot_bearing = self.slot_bearing.expand(b, -1)
        self._half_width = self.half_width.expand(b)
        self._radius = self.radius.expand(b)
        self._starts = self.starts.expand(b, -1, -1)
        v = cfg.vehicles
        self.max_turn_rate = torch.full((n,), v.follower_max_turn_rate, device=dev)
        self.max_turn_rate[0] = v.leader_max_turn_rate
        self.v_min = torch.full((n,), v.follower_min_speed, device=dev)
        self.v_max = torch.full((n,), v.follower_max_speed, device=dev)
        self.v_min[0] = self.v_max[0] = v.leader_speed
        self.initial_speed = torch.full((n,), v.follower_initial_speed, device=dev)
        self.initial_speed[0] = v.leader_speed
        self._set_turn_range()

    def _set_turn_range(self) -> None:
        followers = self.max_turn_rate[1:].expand(self.num_envs, -1)
        leader = leader_turn_range(self.config.vehicles, self._radius).unsqueeze(-1)  # (B, 1)
        self._turn_range = torch.cat((leader, followers), dim=-1)

    def _setup_obstacles(self, obstacles, bank_offset: int) -> None:
        cfg, b = self.config, self.num_envs
        self._clearance = cfg.obstacles.vehicle_start_clearance + cfg.vehicles.vehicle_radius
        self._random_layouts = obstacles is None
        if cfg.randomization.draws_formations and not self._random_layouts:
            raise ValueError(
                "randomised training formations (config.randomization) need random obstacle "
                "layouts (obstacles=None): a fixed layout is cleared around the formation as "
                "given; use config.evaluation() for fixed layouts"
            )
        # Follower-only discs (training only) are the last k of a random layout: the leader never
        # senses them (_sense), they raise no event (_collide), a follower's contact with one
        # costs it the collision penalty once (_collide).
        k = cfg.randomization.follower_only_obstacles if self._random_layouts else 0
        self._follower_only, self._leader_blind = k, None
        if obstacles is None:
            size = max(cfg.obstacles.max_obstacles, 1) + k
            layouts = explicit_layout([], cfg).expand(b, size, 3)
            if k:
                self._follower_disc_config = cfg.replace(min_obstacles=k, max_obstacles=k)
                self._leader_blind = leader_blind(self.num_vehicles, size, k).to(self.device)
        else:
            layouts = fixed_layouts(
                obstacles, cfg, b, self.starts.cpu(), bank_offset, self._clearance
            )
        # (B, M, 3); random layouts are drawn at the first reset
        self.obstacles = layouts.to(self.device, torch.float32).clone()

    def _allocate_state(self) -> None:
        b, n, dev = self.num_envs, self.num_vehicles, self.device
        self.position = torch.zeros(b, n, 2, device=dev)
        self.heading = torch.zeros(b, n, device=dev)
        self.speed = torch.zeros(b, n, device=dev)
        self.turn_rate = torch.zeros(b, n, device=dev)  # last applied omega, rad/s
        self.step_count = torch.zeros(b, dtype=torch.int64, device=dev)
        self.steps_taken = 0  # every env's steps since construction (a resume sets it)
        # each follower touching a follower-only disc at the last step (B, N): entering pays once
        self.follower_only_contact = torch.zeros(b, n - 1, dtype=torch.bool, device=dev)
        d = self.config.disturbances
        self._faults = Faults(self.formation, self.config, b, dev) if d.failures else None
        self._delay = ActuationDelay(d.actuation_delay, b, n, dev) if d.actuation_delay else None

    # ------------------------------------------------------------------ TorchRL hooks
    def _set_seed(self, seed: int | None) -> None:
        # Even seeds only: the evaluation bank uses odd ones (formation.sim.layouts).
        self._gen.manual_seed(2 * int(seed if seed is not None else torch.seed() % 2**62))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        mask = mask.reshape(self.num_envs)
        self._reset_envs(mask)
        # A partial reset: EnvBase.reset keeps the other envs' entries from its input and takes
        # only the reset envs' from this output, so only those are computed; every other row
        # repeats the first reset env's (it is never read).
        envs = None if bool(mask.all()) else mask.nonzero().squeeze(-1)
        k = self.num_envs if envs is None else envs.numel()
        zeros = torch.zeros(k, self.num_vehicles, dtype=torch.int64, device=self.device)
        observed = self._observe(zeros, zeros[:, 0], terms=None, envs=envs)
        if envs is None:
            return observed
        rows = (torch.cumsum(mask, 0) - 1).clamp_min(0)  # env -> its row in `observed`
        return observed[rows]

    def _reset_envs(self, mask: torch.Tensor) -> None:
        cfg = self.config
        m = mask.view(-1, 1)
        draws = cfg.randomization.draws_formations
        if draws:
            self._draw_formations(mask)
        self.position = torch.where(m.unsqueeze(-1), self._starts, self.position)
        self.heading = torch.where(
            m, torch.full_like(self.heading, cfg.vehicles.initial_heading), self.heading
        )
        self.speed = torch.where(m, self.initial_speed, self.speed)
        self.turn_rate = torch.where(m, torch.zeros_like(self.turn_rate), self.turn_rate)
        self.step_count = torch.where(mask, torch.zeros_like(self.step_count), self.step_count)
        self.follower_only_contact = self.follower_only_contact & ~m
        if self._random_layouts:
            k = int(mask.sum())
            if k:
                new = sample_layouts(k, cfg, self._gen, self.starts[0], self.device)
                if self._follower_only:
                    extra = sample_layouts(
                        k, self._follower_disc_config, self._gen, self.starts[0], self.device
                    )
                    new = torch.cat((new, extra), dim=1)
                starts = self._starts[mask] if draws else self.starts
                new = clear_starts(new, starts, self._clearance)
                self.obstacles[mask] = new
        if self._faults is not None:
            self._faults.reset(mask, self._slot_distance, self._slot_bearing, self._gen)
        if self._delay is not None:
            self._delay.reset(mask)

    def _draw_formations(self, mask: torch.Tensor) -> None:
        """New slot distances, bearings, leader widths and starts for the envs in ``mask``."""
        k = int(mask.sum())
        if k == 0:
            return
        drawn = draw_formations(k, self.formation, self.starts[0], self.config, self._gen)
        m = mask.view(-1, 1)
        fill = torch.zeros(self.num_envs, self.num_followers, device=self.device)
        fill[mask] = drawn.slot_distance
        self._slot_distance = torch.where(m, fill, self._slot_distance)
        fill[mask] = drawn.slot_bearing
        self._slot_bearing = torch.where(m, fill, self._slot_bearing)
        per_env = torch.zeros(self.num_envs, device=self.device)
        per_env[mask] = drawn.half_width
        self._half_width = torch.where(mask, per_env, self._half_width)
        per_env[mask] = drawn.radius
        self._radius = torch.where(mask, per_env, self._radius)
        self._set_turn_range()
        starts = self._starts.clone()
        starts[mask] = drawn.starts
        self._starts = starts

    # ------------------------------------------------------------------ the step
    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        omega, accel = self._act(tensordict)
        old_pos, old_heading = self.position, self.heading
        failed = None if self._faults is None else self._faults.step(self.step_count)
        if failed is not None:  # a failed vehicle stands still
            omega, accel = omega.masked_fill(failed, 0.0), accel.masked_fill(failed, 0.0)
        changes = turn_changes(self.config, omega, self.turn_rate)
        self._move(omega, accel)
        if failed is not None:
            self.position = torch.where(failed.unsqueeze(-1), old_pos, self.position)
            self.heading = torch.where(failed, old_heading, self.heading)
            self.speed = self.speed.masked_fill(failed, 0.0)
        senses = self._sense(self.position, self.heading, self.obstacles, with_pairwise=True)
        vehicle_event, root_event, reached, penalised = self._collide(old_pos, senses)
        slots = self.formation_slots()
        slot_error = planar_norm(slots - self.position[:, 1:])  # (B, N), m
        terms = self._rewards(old_pos, slot_error, reached, penalised, senses, changes)
        if failed is not None:  # a failed follower earns nothing
            terms["followers"] = {
                k: v.masked_fill(failed[:, 1:, None], 0) for k, v in terms["followers"].items()
            }
        return self._observe(vehicle_event, root_event, terms, (slots, slot_error), senses)

    def _act(self, tensordict: TensorDictBase) -> tuple[torch.Tensor, torch.Tensor]:
        """The turn rates ``(B, n)`` (rad/s) and accelerations ``(B, n)`` (m/s^2) of the
        actions in ``tensordict``."""
        a_l = tensordict.get(("leader", "action"), None)
        a_f = tensordict.get(("followers", "action"), None)
        if self.validate_actions:
            check_actions(a_l, a_f, self.num_envs, self.num_followers)
        controls = self.action_controls(torch.cat((a_l[..., 0], a_f[..., 0]), dim=-1), a_f[..., 1])
        return controls if self._delay is None else self._delay(*controls)

    def _move(self, omega: torch.Tensor, accel: torch.Tensor) -> None:
        self.position, self.heading, self.speed = unicycle_step(
            self.position,
            self.heading,
            self.speed,
            omega,
            accel,
            self.config.world.dt,
            self.v_min,
            self.v_max,
        )
        self.turn_rate = omega
        self.step_count = self.step_count + 1
        self.steps_taken += 1

    def _sense(
        self,
        position: torch.Tensor,
        heading: torch.Tensor,
        obstacles: torch.Tensor,
        with_pairwise: bool = False,
    ) -> Senses:
        offsets = obstacle_offsets(position, obstacles)
        if (blind := self._leader_blind) is not None:  # the leader never senses follower-only discs
            if (extra := obstacles.shape[1] - blind.shape[-1]) > 0:  # failed vehicles' discs
                blind = torch.nn.functional.pad(blind, (0, extra))
            offsets = offsets._replace(distance=offsets.distance.masked_fill(blind, math.inf))
        block, nearest = sense_obstacles(position, heading, obstacles, self.config, offsets)
        with_pairwise = with_pairwise and not use_grid(self.num_vehicles)  # grid: no pairs
        pairwise = pairwise_offsets(position) if with_pairwise else None
        return Senses(offsets, block, nearest, pairwise)

    def _collide(self, old_pos: torch.Tensor, senses: Senses):
        """Every vehicle's event ``(B, n)``, each env's ``(B,)``, whether the leader reached the
        target ``(B,)`` and which vehicles pay the collision penalty ``(B, n)``."""
        *events, self.follower_only_contact = step_events(
            self.config,
            (old_pos, self.position),
            self.obstacles,
            senses,
            self.target,
            self.step_count,
            (self._follower_only, self.follower_only_contact),
        )
        return events

    def _rewards(self, old_pos, slot_error, reached, penalised, senses: Senses, turn_changes):
        """Every reward term of both groups, ``(B, n_group, 1)`` each."""
        return reward_terms(
            RewardInputs(
                config=self.config,
                distance_before=planar_norm(self.target - old_pos[:, 0]),
                distance_after=planar_norm(self.target - self.position[:, 0]),
                reached=reached,
                leader_collided=penalised[:, 0],
                leader_surface=senses.nearest_surface[:, 0],
                half_width=self._half_width,
                leader_turn_change=turn_changes[0],
                slot_error=slot_error,
                slot_distance=self._tree()[1],
                heading_error=of_vehicles(self.heading, self._tree()[0]) - self.heading[:, 1:],
                followers_collided=penalised[:, 1:],
                follower_turn_change=turn_changes[1],
            )
        )

    # ------------------------------------------------------------------ public helpers
    def action_controls(
        self, turn: torch.Tensor, accel: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The physical controls that actions would give at this step of every env, before any
        actuation delay: :func:`~formation.sim.actions.controls_of` with this episode's turn
        ranges; ``turn`` ``(B, n, *k)``, ``accel`` ``(B, N, *k)``."""
        return controls_of(turn, accel, self._turn_range, self.config.vehicles.follower_max_accel)

    def formation_slots(
        self,
        position: torch.Tensor | None = None,
        heading: torch.Tensor | None = None,
        envs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Followers' desired positions ``p*_j = p_P + d_j (cos(psi_P + beta_j), sin(psi_P +
        beta_j))``, ``(B, N, 2)`` world frame, m.

        Args:
            position: ``(B, n, 2)`` m, heading: ``(B, n)`` rad; default: the current state.
            envs: the indices of the envs ``position`` and ``heading`` belong to (default: all).
        """
        position = self.position if position is None else position
        heading = self.heading if heading is None else heading
        parents, distance, bearing = self._tree()
        if envs is not None:
            bearing, distance = bearing[envs], distance[envs]
            parents = parents if parents.ndim == 1 else parents[envs]
        return slot_positions(position, heading, parents, distance, bearing)

    # ------------------------------------------------------------------ observations
    def _observe(
        self,
        vehicle_event: torch.Tensor,
        root_event: torch.Tensor,
        terms: dict[str, dict[str, torch.Tensor]] | None,
        slots: tuple[torch.Tensor, torch.Tensor] | None = None,
        senses: Senses | None = None,
        envs: torch.Tensor | None = None,
    ) -> TensorDictBase:
        """The TensorDict of the current state (``slots``: the followers' slots and their
        errors, when the step has them); of the envs ``envs`` (indices) only if given."""
        cfg = self.config
        pos, heading, speed = self.position, self.heading, self.speed
        turn_rate, obstacles, step_count = self.turn_rate, self.obstacles, self.step_count
        parents, distance, _ = self._tree()
        half_width, turn_range = self._half_width, self._turn_range[:, 0]
        if envs is not None:
            pos, heading, speed, turn_rate = pos[envs], heading[envs], speed[envs], turn_rate[envs]
            obstacles, step_count = obstacles[envs], step_count[envs]
            distance, half_width, turn_range = distance[envs], half_width[envs], turn_range[envs]
            parents = parents if parents.ndim == 1 else parents[envs]
        if slots is None or senses is None:
            senses = self._sense(pos, heading, obstacles)
            slot = self.formation_slots(pos, heading, envs)
            slots = (slot, planar_norm(slot - pos[:, 1:]))
        seen_pos, seen_heading, seen_senses, seen_slot = pos, heading, senses, slots[0]
        if noisy := max(std := noise_std(cfg, self.steps_taken)) > 0:
            seen_pos, seen_heading = perceived(pos, heading, std, self._gen)
            seen_slot = self.formation_slots(seen_pos, seen_heading, envs)
        if noisy or self._faults is not None:  # failed vehicles are sensed as discs too
            seen = failed_discs(obstacles, seen_pos, self._faults, cfg, envs)
            seen_senses = self._sense(seen_pos, seen_heading, seen)
        leader_obs, follower_obs = observations(
            cfg,
            (seen_pos, seen_heading, speed, turn_rate),
            seen_senses,
            seen_slot,
            parents,
            self.max_turn_rate,
            self.target,
            self.initial_distance,
            (distance, half_width, turn_range),
        )
        state = (pos, heading, speed, step_count)
        return pack(vehicle_event, root_event, terms, (leader_obs, follower_obs), slots, state)

    def __repr__(self) -> str:
        n, b = self.num_vehicles, self.num_envs
        return f"FormationEnv({n} vehicles, num_envs={b}, device={self.device})"
