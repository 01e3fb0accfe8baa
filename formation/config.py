"""Every parameter of the task, grouped, as plain frozen data (no torch code).

``EnvConfig`` holds seven groups: :class:`World`, :class:`Obstacles`, :class:`Vehicles`,
:class:`Sensing`, :class:`Rewards`, :class:`Randomization` (training only) and
:class:`Disturbances` (failures, noise, delay; training and evaluation). Their defaults
are the task of ``docs/task.md``; the recipe's YAML (``env.config``) and ``python -m
formation.evaluate --env GROUP.KEY=VALUE`` set them by the same group and name. Units: m, s,
rad.

Example:
    >>> cfg = EnvConfig().replace(world={"max_steps": 200})
    >>> cfg.world.max_steps, cfg.replace(**{"sensing.sensing_range": 50.0}).sensing.sensing_range
    (200, 50.0)
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Mapping
from dataclasses import dataclass, field
from typing import Any

from formation.config_fields import REMOVED_OPTIONS
from formation.config_fields import add_change as _add
from formation.config_fields import at_least_zero as _at_least_zero
from formation.config_fields import check as _check
from formation.config_fields import check_types as _check_types
from formation.config_fields import finite_pair as _pair

__all__ = ["EnvConfig", "World", "Obstacles", "Vehicles", "Sensing", "Rewards", "Randomization"]
__all__ += ["Disturbances", "GROUPS", "REMOVED_OPTIONS"]


@dataclass(frozen=True)
class World:
    """The map, the target, the start and the clock."""

    map_half_size: float = 250.0
    """The map is [-map_half_size, map_half_size]^2, m [paper: 500 m x 500 m]."""
    target: tuple[float, float] = (210.0, 210.0)
    """Target position, world frame, m [paper]."""
    target_radius: float = 10.0
    """The leader reaches the target within this distance, m."""
    leader_start: tuple[float, float] = (-200.0, -200.0)
    """Leader's initial position, m [paper]; moved inward for formations that would not fit."""
    start_scale: float = 1.0 / math.sqrt(2.0)
    """Followers start at the nominal formation shrunk by this factor."""
    start_margin: float = 10.0
    """Every vehicle starts at least this far inside the map, m."""
    dt: float = 0.5
    """Step length, s."""
    max_steps: int = 400
    """Episode limit in steps."""

    def __post_init__(self) -> None:
        object.__setattr__(self, "target", _pair("target", self.target))
        object.__setattr__(self, "leader_start", _pair("leader_start", self.leader_start))
        _check_types(self)
        _check(
            self,
            [
                (self.dt > 0, "dt must be > 0"),
                (self.max_steps >= 1, "max_steps must be >= 1"),
                (self.map_half_size > 0, "map_half_size must be > 0"),
                (self.target_radius > 0, "target_radius must be > 0"),
                (0 < self.start_scale <= 1, "need 0 < start_scale <= 1"),
                (self.start_margin >= 0, "start_margin must be >= 0"),
            ],
        )


@dataclass(frozen=True)
class Obstacles:
    """The random disc layouts (``docs/task.md``, *World*) and the evaluation bank."""

    min_obstacles: int = 4
    """Fewest discs of a random layout."""
    max_obstacles: int = 8
    """Most discs of a random layout."""
    min_obstacle_radius: float = 8.0
    """m."""
    max_obstacle_radius: float = 20.0
    """m."""
    start_clearance: float = 60.0
    """Obstacle surfaces stay this far from the leader's start, m."""
    vehicle_start_clearance: float = 5.0
    """An obstacle within this distance of any vehicle's start is removed, m."""
    target_clearance: float = 30.0
    """Obstacle surfaces stay this far from the target, m."""
    obstacle_gap: float = 0.0
    """Minimum gap between two obstacles, m."""
    eval_bank_size: int = 100
    """Number of layouts in the evaluation bank: layout i is drawn from seed 2i+1."""

    def __post_init__(self) -> None:
        _check_types(self)
        _check(
            self,
            [
                (
                    0 <= self.min_obstacles <= self.max_obstacles,
                    "need 0 <= min_obstacles <= max_obstacles",
                ),
                (
                    0 < self.min_obstacle_radius <= self.max_obstacle_radius,
                    "need 0 < min_obstacle_radius <= max_obstacle_radius",
                ),
                (self.start_clearance >= 0, "start_clearance must be >= 0"),
                (self.vehicle_start_clearance >= 0, "vehicle_start_clearance must be >= 0"),
                (self.target_clearance >= 0, "target_clearance must be >= 0"),
                (self.obstacle_gap >= 0, "obstacle_gap must be >= 0"),
                (self.eval_bank_size >= 1, "eval_bank_size must be >= 1"),
            ],
        )


@dataclass(frozen=True)
class Vehicles:
    """Unicycle limits of the leader and the followers."""

    vehicle_radius: float = 1.0
    """Vehicle disc radius, m."""
    leader_speed: float = 10.0
    """The leader's constant speed, m/s [paper]."""
    leader_max_turn_rate: float = math.pi / 6
    """Limit of the leader's absolute turn rate, rad/s."""
    follower_max_turn_rate: float = math.pi / 3
    """Limit of the followers' absolute turn rate, rad/s."""
    follower_max_accel: float = 1.0
    """Limit of the followers' absolute acceleration, m/s^2 [paper]."""
    follower_initial_speed: float = 10.0
    """m/s [paper]."""
    follower_min_speed: float = 0.0
    """m/s."""
    follower_max_speed: float = 20.0
    """m/s."""
    initial_heading: float = math.pi / 2
    """Every vehicle's heading at reset, rad (north)."""
    leader_turn_speed_fraction: float = 0.0
    """When > 0, the leader's action +-1 turns it at +-``clamp((this * follower_max_speed -
    leader_speed) / R, leader_min_turn_range, leader_max_turn_rate)``, R the episode's
    formation radius (its farthest slot from the leader), m: turning at omega moves that slot at
    about ``leader_speed + omega * R``, kept at this share of the followers' top speed (0: the
    leader's full turn rate)."""
    leader_min_turn_range: float = 0.05
    """Floor of that formation-aware turn range, rad/s."""

    def __post_init__(self) -> None:
        _check_types(self)
        _check(
            self,
            [
                (self.vehicle_radius > 0, "vehicle_radius must be > 0"),
                (self.leader_speed > 0, "leader_speed must be > 0"),
                (self.leader_max_turn_rate > 0, "leader_max_turn_rate must be > 0"),
                (self.follower_max_turn_rate > 0, "follower_max_turn_rate must be > 0"),
                (self.follower_max_accel > 0, "follower_max_accel must be > 0"),
                (
                    0 <= self.follower_min_speed <= self.follower_max_speed,
                    "need 0 <= follower_min_speed <= follower_max_speed",
                ),
                (self.follower_max_speed > 0, "follower_max_speed must be > 0"),
                (
                    self.leader_turn_speed_fraction == 0
                    or self.leader_turn_speed_fraction * self.follower_max_speed
                    > self.leader_speed,
                    "leader_turn_speed_fraction must be 0 (off) or leave the followers a speed "
                    "margin: leader_turn_speed_fraction * follower_max_speed > leader_speed",
                ),
                (
                    0 < self.leader_min_turn_range <= self.leader_max_turn_rate,
                    "need 0 < leader_min_turn_range <= leader_max_turn_rate",
                ),
            ],
        )


@dataclass(frozen=True)
class Sensing:
    """What each vehicle senses: its range and counts, and the optional observation features
    (``formation.sim.features`` declares every feature)."""

    sensing_range: float = 100.0
    """m."""
    num_sensed_obstacles: int = 4
    """Nearest obstacles each vehicle sees."""
    num_sensed_neighbours: int = 2
    """Nearest other vehicles each follower sees."""
    slot_error_scale: float = 0.0
    """When > 0, followers also see tanh(slot error in their body frame / this), m: a
    fine-grained view of small errors that the error / d features barely resolve."""
    leader_sees_half_width: bool = False
    """The leader also sees its formation's half-width / sensing_range."""
    leader_sees_turn_range: bool = False
    """The leader also sees its turn range / leader_max_turn_rate."""
    leader_sees_turn_rate: bool = False
    """The leader also sees its current turn rate / its turn range."""
    follower_sees_turn_rate: bool = False
    """Followers also see their own current turn rate / follower_max_turn_rate."""

    def __post_init__(self) -> None:
        _check_types(self)
        _check(
            self,
            [
                (self.sensing_range > 0, "sensing_range must be > 0"),
                (self.num_sensed_obstacles >= 1, "num_sensed_obstacles must be >= 1"),
                (self.num_sensed_neighbours >= 1, "num_sensed_neighbours must be >= 1"),
                (self.slot_error_scale >= 0, "slot_error_scale must be >= 0"),
            ],
        )


@dataclass(frozen=True)
class Rewards:
    """Weights and constants of the reward terms (``formation.sim.rewards`` declares every
    term)."""

    goal_reward: float = 100.0
    """The leader's reward on reaching the target."""
    collision_penalty: float = 100.0
    """Paid by a vehicle that collides."""
    leader_clearance_weight: float = 0.0
    """Weight of the leader's clearance term, ``-w * clamp(1 - s / c, 0, 1)``: s the leader's
    distance to the nearest obstacle surface, c the formation's half-width + vehicle_radius +
    leader_clearance_margin (room for the outer followers)."""
    leader_clearance_margin: float = 6.0
    """m."""
    leader_turn_change_weight: float = 0.0
    """Weight of the leader's ``turn_change`` term, ``-w * ((omega_t - omega_{t-1}) / (2 *
    leader_max_turn_rate))^2``."""
    leader_turn_change_free_distance: float = 0.0
    """When > 0, the leader's ``turn_change`` term is multiplied by ``clamp((s - c) / this, 0,
    1)`` (s, c as in the clearance term), m: it costs the full weight in open space and nothing
    next to an obstacle."""
    follower_turn_change_weight: float = 0.0
    """Weight of the followers' ``turn_change`` term, ``-w * ((omega_t - omega_{t-1}) / (2 *
    follower_max_turn_rate))^2``."""
    formation_error_cap: float = 2.0
    """The followers' ``formation`` term is ``-min(|e| / d, this)``."""
    heading_weight: float = 0.1
    """Weight of the followers' ``heading`` term, ``-w * (1 - cos(psi_P - psi)) / 2``."""
    in_slot_bonus: float = 0.1
    """Paid to a follower per step within ``in_slot_radius`` of its slot."""
    in_slot_radius: float = 1.0
    """m."""

    def __post_init__(self) -> None:
        _check_types(self)
        _check(
            self,
            [
                *_at_least_zero(
                    self,
                    "goal_reward collision_penalty leader_clearance_weight leader_clearance_margin "
                    "leader_turn_change_weight leader_turn_change_free_distance "
                    "follower_turn_change_weight",
                ),
                (self.formation_error_cap > 0, "formation_error_cap must be > 0"),
                (self.in_slot_radius > 0, "in_slot_radius must be > 0"),
            ],
        )


@dataclass(frozen=True)
class Randomization:
    """Training-only draws of every episode; all off by default and always off in evaluation
    (:meth:`EnvConfig.evaluation`)."""

    formation_scale_min: float = 1.0
    """Every episode scales all slot distances of an env by a factor drawn uniformly from
    [formation_scale_min, formation_scale_max]."""
    formation_scale_max: float = 1.0
    bearing_jitter: float = 0.0
    """Every episode adds an offset drawn uniformly from [-this, this] rad to each follower's
    slot bearing (kept only where no two slots come closer than the formation's
    min_separation)."""
    leader_width_scale_max: float = 1.0
    """Every episode multiplies the half-width and the radius the leader works with (what it
    sees of them, its clearance term, its turn range) by a factor drawn uniformly from [1,
    this]; the followers' slots are unchanged."""
    start_jitter: float = 0.0
    """Every episode moves each follower's start by an offset drawn uniformly from a disc of
    radius this times its slot distance, m per m (an env where two vehicles would start closer
    than ``min_separation``, or than they start without the offsets, keeps the starts without
    them)."""
    follower_only_obstacles: int = 0
    """Every random layout also has this many discs (drawn the same way, last in
    ``env.obstacles``) that only the followers sense: a follower that comes into contact with
    one pays the collision penalty once, and nothing ends."""
    training_position_noise: float = 0.0
    """Standard deviation of a Gaussian error on every position an observation is computed
    from, added to ``disturbances.position_noise``'s, m: full until the env has taken
    ``training_noise_fade_start`` steps, then falling linearly to zero at
    ``training_noise_fade_end`` (``formation.sim.disturbances.noise_std``)."""
    training_heading_noise: float = 0.0
    """The same for headings, rad."""
    training_noise_fade_start: int = 0
    """Steps of the env (since it was built, a resume's included) at full noise; from
    ``training_noise_fade_end`` on none (0: no fade)."""
    training_noise_fade_end: int = 0

    def __post_init__(self) -> None:
        _check_types(self)
        start, end = self.training_noise_fade_start, self.training_noise_fade_end
        _check(
            self,
            [
                (
                    0 < self.formation_scale_min <= self.formation_scale_max,
                    "need 0 < formation_scale_min <= formation_scale_max",
                ),
                (0 <= self.bearing_jitter < math.pi / 2, "need 0 <= bearing_jitter < pi/2"),
                (0 <= self.start_jitter <= 1, "need 0 <= start_jitter <= 1"),
                (self.leader_width_scale_max >= 1, "leader_width_scale_max must be >= 1"),
                (self.follower_only_obstacles >= 0, "follower_only_obstacles must be >= 0"),
                *_at_least_zero(
                    self, "training_position_noise training_heading_noise training_noise_fade_start"
                ),
                (end == 0 or start <= end, "need training_noise_fade_start <= _end (or _end = 0)"),
            ],
        )

    @property
    def draws_formations(self) -> bool:
        """Whether episodes draw a scaled or jittered formation, jittered starts or a widened
        leader."""
        return (
            self.formation_scale_min != 1.0
            or self.formation_scale_max != 1.0
            or self.bearing_jitter != 0.0
            or self.start_jitter != 0.0
            or self.leader_width_scale_max != 1.0
        )


@dataclass(frozen=True)
class Disturbances:
    """What goes wrong in an episode: vehicles that fail, noisy sensing, late actuation. All
    off by default; unlike :class:`Randomization` they stay on in evaluation."""

    failures: int = 0
    """Followers that fail in every episode (distinct, drawn uniformly; the leader never
    fails), each at a time drawn uniformly from [failure_earliest_time,
    failure_latest_time]: it stops where it is and stays there, a vehicle the others must not
    hit and sense among the discs (at the layouts' smallest radius) as well as among their
    neighbours; its actions are ignored and its rewards are zero. Each of its followers
    re-parents to its nearest surviving ancestor, at the slot it has relative to that ancestor
    in the episode's formation."""
    failure_earliest_time: float = 20.0
    """s after the reset (the settling time of the evaluation's slot error); with failures at
    least one step, ``world.dt``."""
    failure_latest_time: float = 45.0
    """s after the reset (the leader's straight run takes about 58 s); with failures before
    the episode's limit, ``world.max_steps * world.dt``, so every drawn failure happens."""
    position_noise: float = 0.0
    """Standard deviation of the Gaussian error on every position a vehicle's observation is
    computed from (its own and the others'), drawn per vehicle and step, m; the physics, the
    collisions, the rewards and the reported state stay exact."""
    heading_noise: float = 0.0
    """The same for headings, rad."""
    actuation_delay: int = 0
    """Steps between an action and its effect: the env applies the action of this many steps
    before (zero turn and acceleration in the first steps of an episode)."""

    def __post_init__(self) -> None:
        _check_types(self)
        _check(
            self,
            [
                (self.failures >= 0, "failures must be >= 0"),
                (
                    0 <= self.failure_earliest_time <= self.failure_latest_time,
                    "need 0 <= failure_earliest_time <= failure_latest_time",
                ),
                (self.position_noise >= 0, "position_noise must be >= 0"),
                (self.heading_noise >= 0, "heading_noise must be >= 0"),
                (self.actuation_delay >= 0, "actuation_delay must be >= 0"),
            ],
        )


GROUPS: dict[str, type] = {
    "world": World,
    "obstacles": Obstacles,
    "vehicles": Vehicles,
    "sensing": Sensing,
    "rewards": Rewards,
    "randomization": Randomization,
    "disturbances": Disturbances,
}
"""The groups of :class:`EnvConfig`, by the name under which it holds them."""

_GROUP_OF: dict[str, str] = {
    f.name: group for group, cls in GROUPS.items() for f in dataclasses.fields(cls)
}
"""Each field's group (field names are unique across groups)."""


@dataclass(frozen=True)
class EnvConfig:
    """Parameters of :class:`formation.FormationEnv`, in seven groups (``docs/task.md``).

    Build one from its groups (``EnvConfig(world=World(max_steps=200))``), change a copy with
    :meth:`replace`, or read a nested mapping with :meth:`from_dict`. Unknown keys and wrong
    types raise ``TypeError`` naming them; values out of range raise ``ValueError``.
    """

    world: World = field(default_factory=World)
    obstacles: Obstacles = field(default_factory=Obstacles)
    vehicles: Vehicles = field(default_factory=Vehicles)
    sensing: Sensing = field(default_factory=Sensing)
    rewards: Rewards = field(default_factory=Rewards)
    randomization: Randomization = field(default_factory=Randomization)
    disturbances: Disturbances = field(default_factory=Disturbances)

    def __post_init__(self) -> None:
        for name, cls in GROUPS.items():
            if not isinstance(getattr(self, name), cls):
                raise TypeError(
                    f"EnvConfig.{name} must be a {cls.__name__}, got {getattr(self, name)!r}"
                )

    @classmethod
    def from_dict(cls, data: Mapping) -> EnvConfig:
        """Builds a config from a nested mapping ``{group: {key: value}}`` (what
        :meth:`to_dict` writes). A flat mapping of formation 0.1 (``{key: value}``) is read
        too; one that sets a removed option raises ``ValueError`` naming it."""
        if not isinstance(data, Mapping):
            raise TypeError(f"EnvConfig.from_dict needs a mapping, got {type(data).__name__}")
        return cls().replace(**dict(data))

    def replace(self, **changes: Any) -> EnvConfig:
        """A copy with some fields changed.

        Each key is a group name with a mapping (or an instance) of that group's fields
        (``world={"max_steps": 200}``), a dotted ``"group.key"`` (``**{"world.dt": 0.25}``),
        or a bare field name (``max_steps=200``; names are unique across groups).
        """
        per_group: dict[str, dict[str, Any]] = {name: {} for name in GROUPS}
        for key, value in changes.items():
            if not isinstance(key, str):
                raise TypeError(f"EnvConfig keys are strings, got {key!r}")
            if key in GROUPS:
                if isinstance(value, GROUPS[key]):
                    value = dataclasses.asdict(value)
                if not isinstance(value, Mapping):
                    raise TypeError(f"EnvConfig.{key} must be a mapping of its keys, got {value!r}")
                for sub, v in value.items():
                    _add(per_group, GROUPS, key, sub, v)
            elif "." in key:
                group, sub = key.split(".", 1)
                if group not in GROUPS:
                    raise TypeError(
                        f"unknown EnvConfig group {group!r} in {key!r}; groups: {', '.join(GROUPS)}"
                    )
                _add(per_group, GROUPS, group, sub, value)
            elif key in _GROUP_OF:
                _add(per_group, GROUPS, _GROUP_OF[key], key, value)
            elif key in REMOVED_OPTIONS:
                if value != REMOVED_OPTIONS[key]:
                    raise ValueError(
                        f"EnvConfig option {key!r} (= {value!r}) was removed after formation "
                        f"0.1: it lost its experiment (docs/experiments); this version runs "
                        f"only with it off ({REMOVED_OPTIONS[key]!r})"
                    )
            else:
                raise TypeError(
                    f"unknown EnvConfig key {key!r}; groups: {', '.join(GROUPS)}; keys: "
                    f"{', '.join(sorted(_GROUP_OF))}"
                )
        groups = {}
        for name, sub_changes in per_group.items():
            current = getattr(self, name)
            groups[name] = dataclasses.replace(current, **sub_changes) if sub_changes else current
        return EnvConfig(**groups)

    def evaluation(self) -> EnvConfig:
        """This config with the training-only randomisation off: evaluations and validations
        use the formation exactly as given, on layouts without follower-only obstacles."""
        return dataclasses.replace(self, randomization=Randomization())

    def full_leader_steering(self) -> EnvConfig:
        """This config with the formation-aware leader turn range off: the physics the
        classical controller is compared in (its leader has its own formation-aware limits and
        takes the full turn rate when an obstacle needs it)."""
        return self.replace(leader_turn_speed_fraction=0.0)

    def to_dict(self) -> dict:
        """``{group: {key: value}}``, plain Python values (YAML- and JSON-safe)."""
        out = dataclasses.asdict(self)
        out["world"]["target"] = list(self.world.target)
        out["world"]["leader_start"] = list(self.world.leader_start)
        return out
