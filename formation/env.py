"""FormationEnv: a batched TorchRL environment of leader–follower UGV formations.

Thin glue: the state lives in tensors on the env, the physics in :mod:`formation.dynamics`,
collisions in :mod:`formation.geometry`, the tree in :mod:`formation.tree`, layouts in
:mod:`formation.scenario`, observations in :mod:`formation.observations` and rewards in
:mod:`formation.rewards`. Every formation of the batch is stepped at once; vehicles and
environments are tensor dimensions.
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from typing import NamedTuple

import torch
from tensordict import TensorDict, TensorDictBase
from torchrl.data import Bounded, Categorical, Composite, Unbounded
from torchrl.envs import EnvBase

from formation.config import EnvConfig
from formation.dynamics import unicycle_step
from formation.events import Event
from formation.geometry import (
    closest_approach_distance_sq,
    planar_norm,
    push_out_of_discs,
    segment_point_distance_sq,
)
from formation.observations import (
    ObstacleOffsets,
    follower_observation,
    follower_observation_size,
    leader_observation,
    leader_observation_size,
    near_field_features,
    neighbour_features,
    obstacle_offsets,
    pairwise_offsets,
    sense_obstacles,
    wall_features,
)
from formation.rewards import FOLLOWER_TERMS, LEADER_TERMS, follower_terms, leader_terms
from formation.scenario import (
    clear_starts,
    evaluation_bank,
    explicit_layout,
    sample_layouts,
    validation_bank,
)
from formation.tree import Formation, FormationError, as_formation, subtree_radius

__all__ = ["FormationEnv"]

GROUPS = ("leader", "followers")


class SlotState(NamedTuple):
    """The followers' slots and their errors, world frame, m (:meth:`FormationEnv._slot_state`)."""

    slots: torch.Tensor
    """``(B, N, 2)`` the formation's slots."""
    offset: torch.Tensor
    """``(B, N, 2)`` slot - position."""
    error: torch.Tensor
    """``(B, N)`` |slot - position|: what every metric reads."""
    tracked_offset: torch.Tensor
    """``(B, N, 2)`` tracked slot - position: what the follower sees and is paid for (the
    slot pushed out of the discs it senses when ``follower_slot_clearance > 0``, else
    ``offset`` itself)."""
    tracked_error: torch.Tensor
    """``(B, N)`` |tracked slot - position| (else ``error`` itself)."""


class FormationEnv(EnvBase):
    """Leader–follower formations of unicycle UGVs (SPEC.md), ``batch_size=[num_envs]``.

    Groups ``"leader"`` (1 vehicle) and ``"followers"`` (``N = num_vehicles - 1``, in the
    formation's order) are sub-TensorDicts of batch shape ``[num_envs, n]`` holding
    ``observation``, ``action`` (leader ``[..., 1]`` = omega, followers ``[..., 2]`` = (omega, a),
    both in [-1, 1]), ``reward`` ``[..., 1]``, ``done``/``terminated``/``truncated``
    ``[..., 1]``, the state ``position`` ``[..., 2]`` (world frame, m), ``heading`` ``[..., 1]``
    (rad), ``speed`` ``[..., 1]`` (m/s), ``event`` ``[..., 1]`` (this vehicle's
    :class:`~formation.events.Event` at this step) and ``reward_terms`` (one ``[..., 1]`` entry
    per term). Followers also carry ``slot`` ``[..., 2]`` (desired position, world frame) and
    ``slot_error`` ``[..., 1]`` (m). The root holds ``done``/``terminated``/``truncated``
    ``[num_envs, 1]``, ``event`` (what ended the episode) and ``step_count``.

    A vehicle is ``terminated`` only by its own event (the leader: the target or its own
    collision; a follower: its own collision); every other vehicle of an episode that ended is
    ``truncated`` (SPEC.md §7). All vehicles of a formation reset together.

    ``env.obstacles`` ``(num_envs, M, 3)`` holds the current discs ``(x, y, r)``, world frame,
    m. With ``follower_only_obstacles = k`` (random layouts only) its last k discs are the
    follower-only ones: the leader never senses them; a follower senses them and pays the
    collision penalty when it comes into contact with one, but no event is raised and the
    episode goes on.

    Args:
        formation: a :class:`~formation.tree.Formation`, a preset name (``"paper-9"``) or a
            formation file path.
        num_envs: number of formations stepped at once.
        obstacles: ``None`` for a random layout per episode (SPEC.md §2); ``"bank"`` for the
            evaluation bank (env ``i`` always gets bank layout ``(bank_offset + i) % size``);
            ``"validation"`` for the same number of other fixed layouts, for model selection
            (:func:`~formation.scenario.validation_bank`); a list
            of discs ``(x, y, radius)`` used by every env (``[]``: an empty map); or a tensor
            ``(num_envs, M, 3)`` of per-env layouts.
        seed: seeds the env's own generator (the global RNG is never touched).
        config: an :class:`~formation.config.EnvConfig` (default: SPEC.md's values).
        device: torch device.
        bank_offset: first bank layout, with ``obstacles="bank"``.
        validate_actions: check action shapes and NaNs at every step (a clear error instead of a
            silent wrong result); costs one host sync per step.
        mix: more training formations (``Formation``, preset names or files), each with the
            formation's number of followers. Every episode of an env (random layouts only)
            draws one of them with probability ``mix_share`` (uniformly among them), otherwise
            ``formation``; follower ``j`` keeps its place in the ``followers`` group whatever
            the tree, so one follower policy learns following the leader and following a
            follower. ``formation`` stays the one evaluated, rendered and reported.
        mix_share: share of episodes drawn from ``mix``, in (0, 1].
        **overrides: any :class:`~formation.config.EnvConfig` field, e.g. ``max_steps=200``.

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
        mix: Sequence[Formation | str] = (),
        mix_share: float = 0.5,
        **overrides,
    ) -> None:
        if isinstance(num_envs, bool) or not isinstance(num_envs, int) or num_envs < 1:
            raise ValueError(f"num_envs must be a positive integer, got {num_envs!r}")
        if config is None:
            config = EnvConfig()
        elif isinstance(config, Mapping):
            config = EnvConfig.from_dict(config)
        if overrides:
            config = config.replace(**overrides)
        super().__init__(batch_size=torch.Size([num_envs]), device=device)
        self.config = config
        self.formation = as_formation(formation)
        self.validate_actions = validate_actions
        self.num_envs = num_envs
        self.num_vehicles = self.formation.num_vehicles
        self.num_followers = self.formation.num_followers
        self._setup_mix(mix, mix_share, obstacles)
        self._setup_geometry()
        self._setup_obstacles(obstacles, bank_offset)
        self._make_specs()
        self._gen = torch.Generator(device=self.device)
        self._allocate_state()
        self.set_seed(0 if seed is None else seed)

    # ------------------------------------------------------------------ setup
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

    def _setup_mix(self, mix, share: float, obstacles) -> None:
        """``_trees``: the formation, then the ``mix`` formations; their parents, slot
        distances (m) and bearings (rad) stacked ``(T, N)``."""
        trees = [self.formation, *(as_formation(f) for f in mix)]
        for tree in trees[1:]:
            if tree.num_followers != self.num_followers:
                raise FormationError(
                    f"mix formation {tree!r} has {tree.num_followers} followers; every mix "
                    f"formation needs the formation's {self.num_followers}"
                )
        if isinstance(share, bool) or not 0.0 < float(share) <= 1.0:
            raise ValueError(f"mix_share must lie in (0, 1], got {share!r}")
        self._mixed = len(trees) > 1
        if self._mixed and obstacles is not None:
            raise ValueError(
                "mix formations need random obstacle layouts (obstacles=None): a fixed "
                "layout is cleared around the formation as given"
            )
        self.mix_share = float(share)
        self._trees = trees
        self._tree_parent = torch.stack([t.parent_index for t in trees]).to(self.device)
        self._tree_distance = torch.stack([t.distances for t in trees]).to(self.device)
        self._tree_bearing = torch.stack([t.bearings for t in trees]).to(self.device)
        self._depth = max(t.depth for t in trees)
        self._min_separation = min(t.min_separation for t in trees)

    @property
    def mixed(self) -> bool:
        """Whether episodes draw their tree from mix formations (``mix=[...]``), so that a
        follower's parent may differ from the formation's."""
        return self._mixed

    def episode_parents(self) -> torch.Tensor:
        """Each follower's parent in the current episode of every env, ``(B, N)`` vehicle indices
        (0: the leader, ``j``: follower ``j - 1``): the formation's, or with ``mix`` the drawn
        tree's."""
        return self._parent.clone()

    @property
    def trees(self) -> list[Formation]:
        """The formation, then the ``mix`` formations: what :meth:`episode_trees` indexes."""
        return list(self._trees)

    def episode_trees(self) -> torch.Tensor:
        """Which tree each env's current episode uses, ``(B,)`` indices into :attr:`trees` (0:
        the formation; always 0 without ``mix``)."""
        return self._tree.clone()

    def _parents(self, envs: torch.Tensor | None = None) -> torch.Tensor | None:
        """Each follower's parent in the current episodes, ``(B, N)`` vehicle indices (of the
        envs ``envs`` only, if given); None without mix formations (the formation's, in every
        env)."""
        if not self._mixed:
            return None
        return self._parent if envs is None else self._parent[envs]

    def _setup_geometry(self) -> None:
        cfg, dev = self.config, self.device
        nominal = self.formation.nominal_offsets()
        turn = cfg.initial_heading - math.pi / 2  # offsets are for a leader heading north
        c, s = math.cos(turn), math.sin(turn)
        rotation = torch.tensor([[c, -s], [s, c]])
        nominal = nominal @ rotation.T
        starts = torch.tensor(cfg.leader_start) + nominal * cfg.start_scale
        # Move the leader's start inward (large formations only) until every vehicle starts
        # start_margin inside the map and the formation, once spread into its slots, fits too.
        # With randomised training formations, the box holds every formation that can be drawn.
        leader = torch.tensor(cfg.leader_start)
        envelopes = [
            self._formation_envelope(t, t.nominal_offsets() @ rotation.T) for t in self._trees
        ]
        spread = torch.cat([points for points, _ in envelopes])
        reach = torch.cat([r for _, r in envelopes])
        shift = torch.zeros(2)
        for points, margin in ((spread * cfg.start_scale, cfg.start_margin), (spread, 0.0)):
            bound = cfg.map_half_size - margin - cfg.vehicle_radius
            lo = (points - reach).min(0).values + leader + shift
            hi = (points + reach).max(0).values + leader + shift
            if bool(((hi - lo) > 2 * bound).any()):
                raise FormationError(
                    f"the formation spans {float((hi - lo).max()):.1f} m, more than the "
                    f"{2 * bound:.1f} m the map allows (map_half_size={cfg.map_half_size})"
                )
            shift = shift + (-bound - lo).clamp_min(0) - (hi - bound).clamp_min(0)
        self.starts = (starts + shift).to(dev)  # (n, 2) world frame
        target = torch.tensor(cfg.target, device=dev)
        self.target = target
        self.initial_distance = torch.linalg.vector_norm(target - self.starts[0])
        self.parent_index = self.formation.parent_index.to(dev)
        self._parent = self.parent_index.expand(self.num_envs, -1)  # (B, N), mixes only
        self._tree = torch.zeros(self.num_envs, dtype=torch.long, device=dev)  # (B,) into _trees
        self.slot_distance = self.formation.distances.to(dev)
        self.slot_bearing = self.formation.bearings.to(dev)
        self.half_width = torch.tensor(self.formation.half_width(), device=dev)
        # Per-env geometry of the current episodes (the formation as given unless the config
        # randomises training formations): slot distances and bearings (B, N), half-width (B,),
        # starts (B, n, 2).
        b = self.num_envs
        self._slot_distance = self.slot_distance.expand(b, -1)
        self._slot_bearing = self.slot_bearing.expand(b, -1)
        self._half_width = self.half_width.expand(b)
        self.radius = torch.tensor(self.formation.radius(), device=dev)
        self._radius = self.radius.expand(b)
        self._starts = self.starts.expand(b, -1, -1)
        n = self.num_vehicles
        # vehicle pairs (i < j) for the collision test, and which vehicles each pair involves
        self._pair_i, self._pair_j = torch.triu_indices(n, n, 1, device=dev)
        self._pair_flat = self._pair_i * n + self._pair_j
        self._pair_members = torch.zeros(self._pair_i.numel(), n, device=dev)
        pairs = torch.arange(self._pair_i.numel(), device=dev)
        self._pair_members[pairs, self._pair_i] = 1.0
        self._pair_members[pairs, self._pair_j] = 1.0
        self.max_turn_rate = torch.full((n,), cfg.follower_max_turn_rate, device=dev)
        self.max_turn_rate[0] = cfg.leader_max_turn_rate
        self.v_min = torch.full((n,), cfg.follower_min_speed, device=dev)
        self.v_max = torch.full((n,), cfg.follower_max_speed, device=dev)
        self.v_min[0] = self.v_max[0] = cfg.leader_speed
        self.initial_speed = torch.full((n,), cfg.follower_initial_speed, device=dev)
        self.initial_speed[0] = cfg.leader_speed
        self._set_turn_range()

    def _set_turn_range(self) -> None:
        """``_turn_range`` ``(B, n)``: every vehicle's largest turn rate in the current episodes,
        rad/s (the leader's follows its formation's radius, and a follower with followers is
        capped by its subtree's reach, when the config says so), and ``_action_scale``
        ``(B, n)``: its turn rate per unit of action."""
        cfg = self.config
        followers = self.max_turn_rate[1:].expand(self.num_envs, -1)
        leader = cfg.leader_turn_range(self._radius).unsqueeze(-1)  # (B, 1)
        capped = followers
        if cfg.follower_parent_turn_speed > 0:
            offsets = self._offsets(self._slot_distance, self._slot_bearing, self._parents())
            reach = subtree_radius(offsets, self._parent, self._depth)[:, 1:]  # (B, N), m
            cap = cfg.follower_parent_turn_speed / reach.clamp_min(1e-6)
            capped = torch.where(reach > 0, torch.minimum(followers, cap), followers)
        self._turn_range = torch.cat((leader, capped), dim=-1)
        scale = cfg.leader_action_scale(self._radius).unsqueeze(-1)
        self._action_scale = torch.cat((scale, followers), dim=-1)  # rad/s per unit action
        # the leader's largest change of turn rate in one step, rad/s (B, 1)
        self._leader_turn_step = (cfg.leader_slot_accel * cfg.dt / self._radius).unsqueeze(-1)

    def _formation_envelope(
        self, tree: Formation, nominal: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Where the vehicles of any version of ``tree`` this env can draw may sit, relative to
        the leader; ``nominal`` ``(n, 2)``: its offsets at the initial heading, m.

        Returns:
            ``(points, reach)``: ``(2 n, 2)`` the nominal offsets at the smallest and largest
            scale, and ``(2 n, 1)`` a radius around each that bounds the bearing jitter's
            displacement (the sum of ``d * scale_max * jitter`` along the path to the leader)
            plus the start jitter's (``d * scale_max * start_jitter``), m.
        """
        cfg = self.config
        lo, hi = cfg.formation_scale_min, cfg.formation_scale_max
        arc = torch.zeros(self.num_vehicles)
        for j in tree._topological_order():  # once, at construction
            parent = int(tree.parent_index[j])
            arc[j + 1] = arc[parent] + tree.distances[j] * hi * cfg.bearing_jitter
        arc[1:] += tree.distances * hi * cfg.start_jitter
        points = torch.cat((nominal * lo, nominal * hi))
        return points, torch.cat((arc, arc)).unsqueeze(-1)

    def _draw_formations(self, mask: torch.Tensor) -> None:
        """New slot distances, bearings, half-widths and starts for the envs in ``mask``."""
        cfg, k, dev = self.config, int(mask.sum()), self.device
        if k == 0:
            return
        scale = cfg.formation_scale_min + (cfg.formation_scale_max - cfg.formation_scale_min) * (
            torch.rand(k, 1, generator=self._gen, device=dev)
        )
        jitter = (torch.rand(k, self.num_followers, generator=self._gen, device=dev) * 2 - 1) * (
            cfg.bearing_jitter
        )
        distance, bearing, parents = self.slot_distance, self.slot_bearing, None
        if self._mixed:  # which tree each episode uses: 0 the formation, 1.. the mix
            mixed = torch.rand(k, generator=self._gen, device=dev) < self.mix_share
            pick = torch.randint(1, len(self._trees), (k,), generator=self._gen, device=dev).where(
                mixed, 0
            )
            distance, bearing = self._tree_distance[pick], self._tree_bearing[pick]
            parents = self._tree_parent[pick]
            self._parent = self._parent.clone()
            self._parent[mask] = parents
            self._tree = self._tree.clone()
            self._tree[mask] = pick
        distance = distance * scale  # (k, N)
        offsets = self._offsets(distance, bearing + jitter, parents)
        crowded = _closest_gap(offsets) < self._min_separation
        if bool(crowded.any()):  # those envs keep the bearings as given (scaling keeps gaps)
            jitter = torch.where(crowded.unsqueeze(-1), 0.0, jitter)
            offsets = self._offsets(distance, bearing + jitter, parents)
        m = mask.view(-1, 1)
        fill = torch.zeros(self.num_envs, self.num_followers, device=dev)
        fill[mask] = distance
        self._slot_distance = torch.where(m, fill, self._slot_distance)
        fill[mask] = bearing + jitter
        self._slot_bearing = torch.where(m, fill, self._slot_bearing)
        half = torch.zeros(self.num_envs, device=dev)
        turn = cfg.initial_heading - math.pi / 2
        lateral = offsets[..., 0] * math.cos(turn) + offsets[..., 1] * math.sin(turn)
        widen = 1.0
        if cfg.leader_width_scale_max != 1.0:  # what the leader works with, not the slots
            u = torch.rand(k, generator=self._gen, device=dev)
            widen = 1.0 + (cfg.leader_width_scale_max - 1.0) * u
        half[mask] = lateral.abs().amax(-1) * widen
        self._half_width = torch.where(mask, half, self._half_width)
        radius = torch.zeros(self.num_envs, device=dev)
        radius[mask] = torch.linalg.vector_norm(offsets, dim=-1).amax(-1) * widen
        self._radius = torch.where(mask, radius, self._radius)
        self._set_turn_range()
        starts = self._starts.clone()
        starts[mask] = self._jittered_starts(self.starts[0] + offsets * cfg.start_scale, distance)
        self._starts = starts

    def _jittered_starts(self, starts: torch.Tensor, distance: torch.Tensor) -> torch.Tensor:
        """``starts`` ``(k, n, 2)`` (m) with each follower moved by a uniform draw from a disc of
        radius ``start_jitter * distance`` (``(k, N)``, m); an env whose moved vehicles would
        come closer than ``min(min_separation, their closest gap unmoved)`` keeps ``starts``."""
        cfg, dev = self.config, starts.device
        if cfg.start_jitter == 0:
            return starts
        shape = (starts.shape[0], self.num_followers)
        radius = (
            cfg.start_jitter * distance * torch.rand(shape, generator=self._gen, device=dev).sqrt()
        )
        angle = 2 * math.pi * torch.rand(shape, generator=self._gen, device=dev)
        shift = torch.stack((torch.cos(angle), torch.sin(angle)), dim=-1) * radius.unsqueeze(-1)
        moved = torch.cat((starts[:, :1], starts[:, 1:] + shift), dim=1)
        floor = _closest_gap(starts).clamp_max(self._min_separation)
        crowded = _closest_gap(moved) < floor
        return torch.where(crowded.view(-1, 1, 1), starts, moved)

    def _offsets(
        self, distance: torch.Tensor, bearing: torch.Tensor, parents: torch.Tensor | None = None
    ) -> torch.Tensor:
        """Nominal offsets from the leader, world frame at the initial heading, ``(k, n, 2)``.

        Args:
            distance, bearing: ``(k, N)`` slot distances (m) and bearings (rad).
            parents: ``(k, N)`` each follower's parent (vehicle index); default: the
                formation's.
        """
        angle = self.config.initial_heading + bearing
        step = torch.stack((torch.cos(angle), torch.sin(angle)), dim=-1) * distance.unsqueeze(-1)
        offsets = torch.zeros(distance.shape[0], self.num_vehicles, 2, device=distance.device)
        for _ in range(self._depth):  # level by level, all vehicles at once
            parent_offsets = _of_parents(offsets, parents, self.parent_index)
            offsets = torch.cat((offsets[:, :1], parent_offsets + step), dim=1)
        return offsets

    def _setup_obstacles(self, obstacles, bank_offset: int) -> None:
        cfg, b = self.config, self.num_envs
        self._random_layouts = obstacles is None
        if cfg.randomizes_formation and not self._random_layouts:
            raise ValueError(
                "randomised training formations (formation_scale_min/max, bearing_jitter, "
                "start_jitter, leader_width_scale_max) need "
                "random obstacle layouts (obstacles=None): a fixed layout is cleared around the "
                "formation as given; use config.evaluation() for fixed layouts"
            )
        # Follower-only discs (training only) are the last k of a random layout: the leader never
        # senses them (_obstacle_offsets), they raise no event (_collisions), and a follower's
        # contact with one costs it the collision penalty (_entered_follower_only).
        self._follower_only = cfg.follower_only_obstacles if self._random_layouts else 0
        self._leader_blind = None
        if obstacles is None:
            size = max(cfg.layout_size, 1) + self._follower_only
            layouts = explicit_layout([], cfg).expand(b, size, 3)
            if self._follower_only:
                k = self._follower_only
                self._follower_disc_config = cfg.replace(
                    min_obstacles=k, max_obstacles=k, extra_training_obstacles=0
                )
                blind = torch.zeros(1, self.num_vehicles, size, dtype=torch.bool)
                blind[0, 0, size - k :] = True
                self._leader_blind = blind.to(self.device)
        elif isinstance(obstacles, str):
            if obstacles not in ("bank", "validation"):
                raise ValueError(
                    "obstacles must be None, 'bank', 'validation', a list or a tensor, "
                    f"got {obstacles!r}"
                )
            bank = evaluation_bank(cfg) if obstacles == "bank" else validation_bank(cfg)
            index = (torch.arange(b) + int(bank_offset)) % bank.shape[0]
            layouts = clear_starts(bank[index], self.starts.cpu(), self._start_clearance())
        elif isinstance(obstacles, torch.Tensor) and obstacles.ndim == 3:
            if obstacles.shape[0] != b or obstacles.shape[-1] != 3:
                raise ValueError(
                    f"per-env obstacles must have shape ({b}, M, 3), got {tuple(obstacles.shape)}"
                )
            layouts = torch.stack([explicit_layout(o, cfg) for o in obstacles.cpu()])
        else:
            layouts = explicit_layout(obstacles, cfg).expand(b, -1, -1)
        # (B, M, 3); random layouts are drawn at the first reset
        self.obstacles = layouts.to(self.device, torch.float32).clone()

    def _start_clearance(self) -> float:
        return self.config.vehicle_start_clearance + self.config.vehicle_radius

    def _make_specs(self) -> None:
        b, n_f, dev, cfg = self.num_envs, self.num_followers, self.device, self.config

        def group(n: int, obs: int, extra: dict, terms: Sequence[str]) -> Composite:
            return Composite(
                observation=Unbounded((b, n, obs), device=dev),
                position=Unbounded((b, n, 2), device=dev),
                heading=Unbounded((b, n, 1), device=dev),
                speed=Unbounded((b, n, 1), device=dev),
                event=Unbounded((b, n, 1), dtype=torch.int64, device=dev),
                reward_terms=Composite(
                    {t: Unbounded((b, n, 1), device=dev) for t in terms}, shape=(b, n), device=dev
                ),
                **extra,
                shape=(b, n),
                device=dev,
            )

        self.full_observation_spec = Composite(
            leader=group(1, leader_observation_size(cfg), {}, LEADER_TERMS),
            followers=group(
                n_f,
                follower_observation_size(cfg),
                {
                    "slot": Unbounded((b, n_f, 2), device=dev),
                    "slot_error": Unbounded((b, n_f, 1), device=dev),
                },
                FOLLOWER_TERMS,
            ),
            event=Unbounded((b, 1), dtype=torch.int64, device=dev),
            step_count=Unbounded((b, 1), dtype=torch.int64, device=dev),
            shape=(b,),
            device=dev,
        )
        self.full_action_spec = Composite(
            leader=Composite(action=Bounded(-1.0, 1.0, (b, 1, 1), device=dev), shape=(b, 1)),
            followers=Composite(action=Bounded(-1.0, 1.0, (b, n_f, 2), device=dev), shape=(b, n_f)),
            shape=(b,),
            device=dev,
        )
        self.full_reward_spec = Composite(
            leader=Composite(reward=Unbounded((b, 1, 1), device=dev), shape=(b, 1)),
            followers=Composite(reward=Unbounded((b, n_f, 1), device=dev), shape=(b, n_f)),
            shape=(b,),
            device=dev,
        )

        def flags(*shape: int) -> dict:
            return {
                k: Categorical(2, (*shape, 1), dtype=torch.bool, device=dev)
                for k in ("done", "terminated", "truncated")
            }

        self.full_done_spec = Composite(
            **flags(b),
            leader=Composite(**flags(b, 1), shape=(b, 1)),
            followers=Composite(**flags(b, n_f), shape=(b, n_f)),
            shape=(b,),
            device=dev,
        )

    def _allocate_state(self) -> None:
        b, n, dev = self.num_envs, self.num_vehicles, self.device
        self.position = torch.zeros(b, n, 2, device=dev)
        self.heading = torch.zeros(b, n, device=dev)
        self.speed = torch.zeros(b, n, device=dev)
        self.turn_rate = torch.zeros(b, n, device=dev)  # last applied omega, rad/s
        self.step_count = torch.zeros(b, dtype=torch.int64, device=dev)
        # each follower touching a follower-only disc at the last step (B, N): entering pays once
        self.follower_only_contact = torch.zeros(b, n - 1, dtype=torch.bool, device=dev)

    # ------------------------------------------------------------------ TorchRL hooks
    def _set_seed(self, seed: int | None) -> None:
        # Even seeds only: the evaluation bank uses odd ones (formation.scenario).
        self._gen.manual_seed(2 * int(seed if seed is not None else torch.seed() % 2**62))

    def _reset(self, tensordict: TensorDictBase | None = None, **kwargs) -> TensorDictBase:
        mask = None if tensordict is None else tensordict.get("_reset", None)
        if mask is None:
            mask = torch.ones(self.num_envs, dtype=torch.bool, device=self.device)
        mask = mask.reshape(self.num_envs)
        self._reset_envs(mask)
        if bool(mask.all()):
            zeros = torch.zeros(
                self.num_envs, self.num_vehicles, dtype=torch.int64, device=self.device
            )
            return self._observe(zeros, zeros[:, 0], terms=None)
        # A partial reset: EnvBase.reset keeps the other envs' entries from its input and takes
        # only the reset envs' from this output, so only those are computed; every other row
        # repeats the first reset env's (it is never read).
        envs = mask.nonzero().squeeze(-1)
        zeros = torch.zeros(envs.numel(), self.num_vehicles, dtype=torch.int64, device=self.device)
        observed = self._observe(zeros, zeros[:, 0], terms=None, envs=envs)
        rows = (torch.cumsum(mask, 0) - 1).clamp_min(0)  # env -> its row in `observed`
        return observed[rows]

    def _reset_envs(self, mask: torch.Tensor) -> None:
        cfg = self.config
        m = mask.view(-1, 1)
        draws = cfg.randomizes_formation or self._mixed  # per-env formations and starts
        if draws:
            self._draw_formations(mask)
        self.position = torch.where(m.unsqueeze(-1), self._starts, self.position)
        self.heading = torch.where(
            m, torch.full_like(self.heading, cfg.initial_heading), self.heading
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
                    if cfg.follower_only_on_paths:
                        extra = self._onto_slot_paths(extra, mask)
                    new = torch.cat((new, extra), dim=1)
                starts = self._starts[mask] if draws else self.starts
                new = clear_starts(new, starts, self._start_clearance())
                self.obstacles[mask] = new

    def _onto_slot_paths(self, discs: torch.Tensor, mask: torch.Tensor) -> torch.Tensor:
        """``discs`` ``(k, F, 3)`` (the follower-only discs of the envs in ``mask``) with the
        first ``follower_only_on_paths`` centred on a random follower's slot line: the leader's
        straight line from its start to the target, shifted by that follower's slot offset (the
        env's current formation, turned to face the target), m."""
        cfg, dev, p = self.config, self.device, self.config.follower_only_on_paths
        envs = mask.nonzero().squeeze(-1)
        k = envs.numel()
        start = self.starts[0]
        line = self.target - start
        turn = torch.atan2(line[1], line[0]) - cfg.initial_heading  # every bearing turned by it
        offsets = self._offsets(
            self._slot_distance[envs], self._slot_bearing[envs] + turn, self._parents(envs)
        )[:, 1:]  # (k, N, 2) world frame, the formation facing the target
        who = torch.randint(0, self.num_followers, (k, p), generator=self._gen, device=dev)
        u = torch.rand(k, p, 2, generator=self._gen, device=dev)
        along = 0.15 + 0.7 * u[..., :1]  # (k, p, 1)
        normal = torch.stack((-line[1], line[0])) / torch.linalg.vector_norm(line)
        across = (u[..., 1:] * 2 - 1) * discs[:, :p, 2:]
        shift = offsets.gather(1, who.unsqueeze(-1).expand(-1, -1, 2))
        centre = start + along * line + shift + across * normal
        return torch.cat((torch.cat((centre, discs[:, :p, 2:]), -1), discs[:, p:]), dim=1)

    def _step(self, tensordict: TensorDictBase) -> TensorDictBase:
        cfg = self.config
        a_l = tensordict.get(("leader", "action"))
        a_f = tensordict.get(("followers", "action"))
        if self.validate_actions:
            self._check_actions(a_l, a_f)
        omega, accel = self.action_controls(
            torch.cat((a_l[..., 0], a_f[..., 0]), dim=-1), a_f[..., 1]
        )
        old_pos = self.position
        pos, heading, speed = unicycle_step(
            old_pos, self.heading, self.speed, omega, accel, cfg.dt, self.v_min, self.v_max
        )
        before = planar_norm(self.target - old_pos[:, 0])
        # changes of turn rate / twice the limit, (B,) leader and (B, N) followers, only where
        # a term weighs them
        turn_change = follower_turn_change = None
        if cfg.leader_turn_change_weight > 0:
            limit = (
                self._turn_range[:, 0]
                if cfg.leader_turn_change_per_range
                else cfg.leader_max_turn_rate
            )
            turn_change = (omega[:, 0] - self.turn_rate[:, 0]) / (2 * limit)
        if cfg.follower_turn_change_weight > 0:
            follower_turn_change = (omega[:, 1:] - self.turn_rate[:, 1:]) / (
                2 * cfg.follower_max_turn_rate
            )
        self.position, self.heading, self.speed, self.turn_rate = pos, heading, speed, omega
        self.step_count = self.step_count + 1

        offsets = self._obstacle_offsets(pos, self.obstacles)
        obstacle_block, nearest_surface = sense_obstacles(
            pos, heading, self.obstacles, cfg, offsets
        )
        pairwise = pairwise_offsets(pos)
        vehicle_event = self._collisions(old_pos, pos, nearest_surface, pairwise, offsets)
        collided = vehicle_event > 0
        after = planar_norm(self.target - pos[:, 0])
        reached = (after <= cfg.target_radius) & ~collided[:, 0]
        vehicle_event[:, 0] = torch.where(reached, Event.GOAL, vehicle_event[:, 0])

        any_collision = collided.any(-1)
        # the highest-priority (lowest) collision code of each env; a float reduction is faster
        worst = torch.where(collided, vehicle_event, 99).to(torch.float32).amin(-1).long()
        root_event = torch.where(any_collision, worst, torch.zeros_like(worst))
        root_event = torch.where(~any_collision & reached, Event.GOAL, root_event)
        timeout = (self.step_count >= cfg.max_steps) & (root_event == Event.NONE)
        root_event = torch.where(timeout, Event.TIME_LIMIT, root_event)

        slot_state = self._slot_state(pos, heading, self.obstacles, offsets)
        penalised = collided
        if self._follower_only:
            entered = self._entered_follower_only(old_pos, pos, offsets)
            penalised = torch.cat((collided[:, :1], collided[:, 1:] | entered), dim=1)
        terms = self._reward_terms(
            slot_state.tracked_error,
            before,
            after,
            reached,
            penalised,
            nearest_surface,
            turn_change,
            follower_turn_change,
        )
        return self._observe(vehicle_event, root_event, terms, slot_state, obstacle_block, pairwise)

    def action_controls(
        self, turn: torch.Tensor, accel: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """The physical controls that actions would give at this step of every env.

        Args:
            turn: ``(B, n, *k)`` every vehicle's turn action (the leader first), clamped to
                [-1, 1]; ``*k``: any trailing dims, e.g. candidate actions.
            accel: ``(B, N, *k)`` the followers' acceleration actions, clamped to [-1, 1]
                (the leader's speed is constant).

        Returns:
            ``(omega, accel)``: ``(B, n, *k)`` turn rates (rad/s), within each vehicle's turn
            range of this episode, and accelerations (m/s^2; 0 for the leader).
        """
        cfg = self.config
        tail = (1,) * (turn.ndim - 2)
        turn_range = self._turn_range.view(*self._turn_range.shape, *tail)
        frac = turn.clamp(-1.0, 1.0)
        if cfg.leader_turn_range_clips or cfg.follower_parent_turn_speed > 0:
            scale = self._action_scale.view(*self._action_scale.shape, *tail)
            omega = torch.minimum(torch.maximum(frac * scale, -turn_range), turn_range)
        else:
            omega = frac * turn_range
        if cfg.leader_slot_accel > 0:
            last = self.turn_rate[:, :1].view(-1, 1, *tail)
            step = self._leader_turn_step.view(-1, 1, *tail)
            leader = torch.minimum(torch.maximum(omega[:, :1], last - step), last + step)
            omega = torch.cat((leader, omega[:, 1:]), dim=1)
        accel = torch.cat((torch.zeros_like(accel[:, :1]), accel.clamp(-1.0, 1.0)), dim=1)
        return omega, accel * cfg.follower_max_accel

    # ------------------------------------------------------------------ pieces of a step
    def _obstacle_offsets(self, pos: torch.Tensor, obstacles: torch.Tensor) -> ObstacleOffsets:
        """:func:`~formation.observations.obstacle_offsets`, with the follower-only discs at
        infinite distance from the leader, so that it never senses them."""
        offsets = obstacle_offsets(pos, obstacles)
        if self._leader_blind is None:
            return offsets
        return offsets._replace(distance=offsets.distance.masked_fill(self._leader_blind, math.inf))

    def _check_actions(self, a_l: torch.Tensor, a_f: torch.Tensor) -> None:
        for name, a, width in (("leader", a_l, 1), ("followers", a_f, 2)):
            expected = (self.num_envs, 1 if name == "leader" else self.num_followers, width)
            if tuple(a.shape) != expected:
                raise ValueError(
                    f"({name!r}, 'action') must have shape {expected} (num_envs, vehicles, "
                    f"{'omega' if width == 1 else 'omega, a'}), got {tuple(a.shape)}"
                )
            if a.numel() and not torch.isfinite(a.abs().amax()):  # amax propagates NaN
                raise ValueError(f"({name!r}, 'action') contains NaN or infinite values")

    def _collisions(
        self,
        old_pos: torch.Tensor,
        pos: torch.Tensor,
        nearest_surface: torch.Tensor,
        pairwise: tuple[torch.Tensor, torch.Tensor],
        offsets: ObstacleOffsets,
    ) -> torch.Tensor:
        """Each vehicle's own collision code at this step, ``(B, n)`` int64 (0: none).

        Follower-only discs never give a code (:meth:`_entered_follower_only`).

        Args:
            old_pos, pos: ``(B, n, 2)`` positions before and after the step, m.
            nearest_surface: ``(B, n)`` from each vehicle's new position to the nearest
                obstacle surface, m (:func:`~formation.observations.sense_obstacles`).
            pairwise: :func:`~formation.observations.pairwise_offsets` of ``pos``.
            offsets: :meth:`_obstacle_offsets` of ``pos``.
        """
        cfg = self.config
        r = cfg.vehicle_radius
        discs, surface = self.obstacles, nearest_surface
        if self._follower_only:  # the ordinary discs only
            k = self._follower_only
            discs = discs[:, :-k]
            surface = (offsets.distance[..., :-k] - discs[:, None, :, 2]).amin(-1)
        at_next, along = self._disc_contact(old_pos, pos, discs, surface)
        i, j, flat = self._pair_i, self._pair_j, self._pair_flat
        x0, y0 = old_pos[..., 0], old_pos[..., 1]
        gap_sq = closest_approach_distance_sq(  # (B, pairs)
            x0.index_select(1, i) - x0.index_select(1, j),
            y0.index_select(1, i) - y0.index_select(1, j),
            pairwise[0].flatten(1).index_select(1, flat),
            pairwise[1].flatten(1).index_select(1, flat),
        )
        hit_pair = (gap_sq < 4 * r * r).to(pos.dtype)
        hit_vehicle = (hit_pair @ self._pair_members) > 0
        outside = (pos.abs() > cfg.map_half_size - r).any(-1)
        code = torch.zeros_like(self.step_count).unsqueeze(-1).expand_as(at_next).clone()
        for event, hit in (
            (Event.OUT_OF_MAP, outside),
            (Event.VEHICLE, hit_vehicle),
            (Event.ROUTE, along),
            (Event.OBSTACLE, at_next),
        ):  # the last write wins: highest priority last
            code = torch.where(hit, int(event), code)
        return code

    def _disc_contact(
        self, old_pos: torch.Tensor, pos: torch.Tensor, discs: torch.Tensor, surface: torch.Tensor
    ) -> tuple[torch.Tensor, torch.Tensor]:
        """Which vehicles touch one of ``discs`` ``(B, m, 3)``: ``(B, n)`` bool at the next state
        (``surface``: ``(B, n)`` each new position's distance to the nearest of their surfaces,
        m), and ``(B, n)`` bool along the route from ``old_pos`` to ``pos`` ``(B, n, 2)``, m."""
        r = self.config.vehicle_radius
        reach = (discs[..., 2] + r).unsqueeze(1)  # (B, 1, m)
        along = (segment_point_distance_sq(old_pos, pos, discs[..., :2]) < reach * reach).any(-1)
        return surface < r, along

    def _entered_follower_only(
        self, old_pos: torch.Tensor, pos: torch.Tensor, offsets: ObstacleOffsets
    ) -> torch.Tensor:
        """``(B, N)`` bool: the followers that came into contact with a follower-only disc at
        this step (at the next state or along the route). Such a contact costs the follower the
        collision penalty once but ends nothing: the episode, and the leader's task, go on as if
        the disc were not there. Updates ``follower_only_contact``."""
        discs = self.obstacles[:, -self._follower_only :]
        surface = (offsets.distance[:, 1:, -self._follower_only :] - discs[:, None, :, 2]).amin(-1)
        at_next, along = self._disc_contact(old_pos[:, 1:], pos[:, 1:], discs, surface)
        contact = at_next | along
        entered = contact & ~self.follower_only_contact
        self.follower_only_contact = contact
        return entered

    def _reward_terms(
        self,
        error,
        before,
        after,
        reached,
        collided,
        nearest_surface,
        turn_change,
        follower_turn_change=None,
    ) -> dict[str, dict[str, torch.Tensor]]:
        """Reward terms of both groups; ``error``: ``(B, N)`` the followers' slot errors, m;
        ``nearest_surface``: ``(B, n)`` each vehicle's distance to the nearest obstacle surface,
        m;
        ``turn_change``: ``(B,)`` the leader's change of turn rate / (2 leader_max_turn_rate), or
        None (the term is off); ``follower_turn_change``: ``(B, N)`` the followers' / (2
        follower_max_turn_rate), or None (off)."""
        cfg = self.config
        surface = nearest_surface[:, 0]  # the leader's
        parent_heading = _of_parents(self.heading, self._parents(), self.parent_index)
        heading_error = parent_heading - self.heading[:, 1:]
        turn = self.turn_rate[:, 0] / self.max_turn_rate[0]
        clearance = self._half_width + (cfg.vehicle_radius + cfg.leader_clearance_margin)
        spare = max(cfg.follower_max_speed - cfg.leader_speed, 1e-6)
        turn_speed = self.turn_rate[:, 0].abs() * self._radius / spare
        gate = None
        if turn_change is not None and cfg.leader_turn_change_free_distance > 0:
            room = (surface - clearance) / cfg.leader_turn_change_free_distance
            gate = room.clamp(0.0, 1.0)
        gap = nearest_surface[:, 1:] - cfg.vehicle_radius if cfg.follower_clearance_weight else None
        follow = follower_terms(
            error,
            self._slot_distance,
            heading_error,
            collided[:, 1:],
            cfg,
            gap,
            follower_turn_change,
        )
        lead = leader_terms(
            before,
            after,
            reached,
            collided[:, 0],
            turn,
            surface / clearance,
            turn_speed,
            cfg,
            turn_change,
            gate,
            follow["formation"].mean(-1) if cfg.leader_formation_weight > 0 else None,
        )
        return {
            "leader": {k: v.view(-1, 1, 1) for k, v in lead.items()},
            "followers": {k: v.unsqueeze(-1) for k, v in follow.items()},
        }

    def _slot_state(
        self,
        position: torch.Tensor,
        heading: torch.Tensor,
        obstacles: torch.Tensor,
        offsets: ObstacleOffsets,
        envs: torch.Tensor | None = None,
    ) -> SlotState:
        """The followers' :class:`SlotState`. ``obstacles`` ``(B, M, 3)`` and ``offsets``
        (:meth:`_obstacle_offsets` of ``position``) belong to the same envs; other arguments as
        :meth:`formation_slots`."""
        cfg = self.config
        slots = self.formation_slots(position, heading, envs)
        offset = slots - position[:, 1:]
        error = planar_norm(offset)
        if cfg.follower_slot_clearance <= 0:
            return SlotState(slots, offset, error, offset, error)
        radius = obstacles[:, None, :, 2]
        sensed = offsets.distance[:, 1:] - radius < cfg.sensing_range
        gap = cfg.vehicle_radius + cfg.follower_slot_clearance
        across = None
        if cfg.follower_slot_push_across:
            angle = _of_parents(heading, self._parents(envs), self.parent_index) + math.pi / 2
            across = torch.stack((torch.cos(angle), torch.sin(angle)), dim=-1)
        tracked = push_out_of_discs(slots, obstacles, gap, sensed, across) - position[:, 1:]
        return SlotState(slots, offset, error, tracked, planar_norm(tracked))

    def formation_slots(
        self,
        position: torch.Tensor | None = None,
        heading: torch.Tensor | None = None,
        envs: torch.Tensor | None = None,
    ) -> torch.Tensor:
        """Followers' desired positions, ``(B, N, 2)`` world frame, m.

        Args:
            position: ``(B, n, 2)`` m, heading: ``(B, n)`` rad; default: the current state.
            envs: the indices of the envs ``position`` and ``heading`` belong to (default: all).
        """
        position = self.position if position is None else position
        heading = self.heading if heading is None else heading
        bearing, distance = self._slot_bearing, self._slot_distance
        if envs is not None:
            bearing, distance = bearing[envs], distance[envs]
        parents, idx = self._parents(envs), self.parent_index
        angle = _of_parents(heading, parents, idx) + bearing
        offset = torch.stack((torch.cos(angle), torch.sin(angle)), dim=-1)
        return _of_parents(position, parents, idx) + distance.unsqueeze(-1) * offset

    def slot_velocity(self, envs: torch.Tensor | None = None) -> torch.Tensor:
        """The followers' slots' velocity from their parents' motion, ``(B, N, 2)`` world frame,
        m/s (:func:`_slot_velocity`); of the envs ``envs`` (indices) only if given."""
        heading, speed, turn_rate = self.heading, self.speed, self.turn_rate
        bearing, distance = self._slot_bearing, self._slot_distance
        if envs is not None:
            heading, speed, turn_rate = heading[envs], speed[envs], turn_rate[envs]
            bearing, distance = bearing[envs], distance[envs]
        parents, idx = self._parents(envs), self.parent_index
        return _slot_velocity(
            _of_parents(heading, parents, idx),
            _of_parents(speed, parents, idx),
            _of_parents(turn_rate, parents, idx),
            distance,
            bearing,
        )

    def _observe(
        self,
        vehicle_event: torch.Tensor,
        root_event: torch.Tensor,
        terms: dict[str, dict[str, torch.Tensor]] | None,
        slot_state: SlotState | None = None,
        obstacle_block: torch.Tensor | None = None,
        pairwise: tuple[torch.Tensor, torch.Tensor] | None = None,
        envs: torch.Tensor | None = None,
    ) -> TensorDictBase:
        """The TensorDict of the current state; of the envs ``envs`` (indices) only if given."""
        cfg, n_f = self.config, self.num_followers
        pos, heading, speed = self.position, self.heading, self.speed
        turn_rate, obstacles, step_count = self.turn_rate, self.obstacles, self.step_count
        if envs is not None:
            pos, heading, speed, turn_rate = pos[envs], heading[envs], speed[envs], turn_rate[envs]
            obstacles, step_count = obstacles[envs], step_count[envs]
        b = pos.shape[0]
        parents, idx = self._parents(envs), self.parent_index
        distance, half_width, radius = self._slot_distance, self._half_width, self._radius
        turn_range = self._turn_range[:, 0]
        if envs is not None:
            distance, half_width, radius = distance[envs], half_width[envs], radius[envs]
            turn_range = turn_range[envs]
        if slot_state is None or obstacle_block is None:
            offsets = self._obstacle_offsets(pos, obstacles)
            obstacle_block = sense_obstacles(pos, heading, obstacles, cfg, offsets)[0]
            slot_state = self._slot_state(pos, heading, obstacles, offsets, envs)
        slots, slot_error, tracked_vec = (
            slot_state.slots,
            slot_state.error,
            slot_state.tracked_offset,
        )
        leader_obs = leader_observation(
            pos[:, :1],
            heading[:, :1],
            self.target,
            self.initial_distance.expand(b, 1),
            obstacle_block[:, :1],
            half_width.view(b, 1),
            cfg,
            radius.view(b, 1),
            turn_range.view(b, 1),
            turn_rate[:, :1],
        )
        turn_fraction = turn_rate / self.max_turn_rate  # (B, n), each vehicle's last omega / limit
        parent_heading = _of_parents(heading, parents, idx)
        parent_speed = _of_parents(speed, parents, idx)
        neighbour_block = neighbour_features(pos, heading, cfg, pairwise)
        near_field = slot_velocity = None
        if cfg.follower_near_field_scale > 0:
            near_field = near_field_features(obstacle_block[:, 1:], neighbour_block, cfg)
        if cfg.follower_sees_slot_velocity:
            bearing = self._slot_bearing if envs is None else self._slot_bearing[envs]
            parent_turn = _of_parents(turn_rate, parents, idx)
            slot_velocity = _slot_velocity(
                parent_heading,
                parent_speed,
                parent_turn,
                distance,
                bearing,
                swing_cap=cfg.slot_velocity_swing_cap,
            )
        follower_obs = follower_observation(
            tracked_vec,
            heading[:, 1:],
            speed[:, 1:],
            parent_heading,
            parent_speed,
            _of_parents(turn_fraction, parents, idx),
            distance,
            obstacle_block[:, 1:],
            neighbour_block,
            cfg,
            wall_features(pos[:, 1:], heading[:, 1:], cfg) if cfg.follower_sees_walls else None,
            turn_fraction[:, 1:] if cfg.follower_sees_turn_rate else None,
            near_field,
            slot_velocity,
        )
        ended = root_event != Event.NONE
        own = (vehicle_event > 0) & (vehicle_event != Event.TIME_LIMIT)
        terminated = own.unsqueeze(-1)
        truncated = ended.view(b, 1, 1) & ~terminated
        done = terminated | truncated
        root_terminated = terminated.any(1)
        root_done = ended.view(b, 1)
        is_step = terms is not None
        if terms is None:
            zeros_l = torch.zeros(b, 1, 1, device=self.device)
            zeros_f = torch.zeros(b, n_f, 1, device=self.device)
            terms = {
                "leader": {k: zeros_l for k in LEADER_TERMS},
                "followers": {k: zeros_f for k in FOLLOWER_TERMS},
            }
        out = {
            "leader": {
                "observation": leader_obs,
                "position": pos[:, :1],
                "heading": heading[:, :1, None],
                "speed": speed[:, :1, None],
                "event": vehicle_event[:, :1, None],
                "reward_terms": terms["leader"],
                "done": done[:, :1],
                "terminated": terminated[:, :1],
                "truncated": truncated[:, :1],
            },
            "followers": {
                "observation": follower_obs,
                "position": pos[:, 1:],
                "heading": heading[:, 1:, None],
                "speed": speed[:, 1:, None],
                "slot": slots,
                "slot_error": slot_error.unsqueeze(-1),
                "event": vehicle_event[:, 1:, None],
                "reward_terms": terms["followers"],
                "done": done[:, 1:],
                "terminated": terminated[:, 1:],
                "truncated": truncated[:, 1:],
            },
            "event": root_event.view(b, 1),
            "step_count": step_count.view(b, 1),
            "done": root_done,
            "terminated": root_terminated,
            "truncated": root_done & ~root_terminated,
        }
        for group, size in (("leader", 1), ("followers", n_f)):
            entries = out[group]
            if is_step:
                entries["reward"] = sum(terms[group].values())
            shape = torch.Size([b, size])
            entries["reward_terms"] = TensorDict(entries["reward_terms"], batch_size=shape)
            out[group] = TensorDict(entries, batch_size=shape)
        return TensorDict(out, batch_size=torch.Size([b]), device=self.device)

    def __repr__(self) -> str:
        return (
            f"FormationEnv({self.num_vehicles} vehicles, num_envs={self.num_envs}, "
            f"device={self.device})"
        )


def _of_parents(
    values: torch.Tensor, parents: torch.Tensor | None, parent_index: torch.Tensor
) -> torch.Tensor:
    """Each follower's parent's entry of ``values`` ``(b, n, ...)``: ``(b, N, ...)``.

    ``parents`` ``(b, N)``: each env's parent indices, or None: ``parent_index`` ``(N,)`` in
    every env."""
    if parents is None:
        return values.index_select(1, parent_index)
    index = parents.view(*parents.shape, *([1] * (values.dim() - 2)))
    return values.gather(1, index.expand(-1, -1, *values.shape[2:]))


def _slot_velocity(
    parent_heading: torch.Tensor,
    parent_speed: torch.Tensor,
    parent_turn_rate: torch.Tensor,
    distance: torch.Tensor,
    bearing: torch.Tensor,
    swing_cap: float = 0.0,
) -> torch.Tensor:
    """The slots' velocity, ``(b, N, 2)`` world frame, m/s: the parent's velocity plus its turn
    rate times the slot offset turned by 90 degrees, the time derivative of
    :meth:`FormationEnv.formation_slots` at constant parent speed and turn rate.

    Args:
        parent_heading (rad), parent_speed (m/s), parent_turn_rate (rad/s): ``(b, N)`` each
            follower's parent's; distance (m), bearing (rad): ``(b, N)`` its slot's.
        swing_cap: > 0: the turn's part, ``parent_turn_rate * distance``, clipped to ±this, m/s.
    """
    swing = parent_turn_rate * distance  # m/s across the offset
    if swing_cap > 0:
        swing = swing.clamp(-swing_cap, swing_cap)
    angle = parent_heading + bearing
    return torch.stack(
        (
            parent_speed * torch.cos(parent_heading) - swing * torch.sin(angle),
            parent_speed * torch.sin(parent_heading) + swing * torch.cos(angle),
        ),
        dim=-1,
    )


def _closest_gap(points: torch.Tensor) -> torch.Tensor:
    """The smallest distance between two of the ``(k, n, 2)`` points of each row, ``(k,)``, m."""
    n = points.shape[-2]
    apart = torch.eye(n, device=points.device) * 1e9
    return (torch.cdist(points, points) + apart).amin((-1, -2))
