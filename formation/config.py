"""Every parameter of the task, with SPEC.md's defaults.

``[paper]`` values come from the paper's tables, ``[ours]`` are this project's choices (SPEC.md
marks each). Units: m, s, rad.
"""

from __future__ import annotations

import dataclasses
import math
from dataclasses import dataclass

import torch

__all__ = ["EnvConfig"]


@dataclass(frozen=True)
class EnvConfig:
    """Parameters of :class:`formation.FormationEnv` (SPEC.md §2, §3, §5, §7).

    Unknown keys and wrong types are rejected by :meth:`replace` / :meth:`from_dict`.
    """

    # World (§2)
    map_half_size: float = 250.0
    """The map is [-map_half_size, map_half_size]^2, m [paper: 500 m x 500 m]."""
    target: tuple[float, float] = (210.0, 210.0)
    """Target position, m [paper]."""
    target_radius: float = 10.0
    """The leader reaches the target within this distance, m [ours]."""
    leader_start: tuple[float, float] = (-200.0, -200.0)
    """Leader's initial position, m [paper]; moved inward for formations that would not fit."""
    start_scale: float = 1.0 / math.sqrt(2.0)
    """Followers start at the nominal formation shrunk by this factor [inferred from the paper]."""
    start_margin: float = 10.0
    """Every vehicle starts at least this far inside the map, m [ours]."""
    dt: float = 0.5
    """Step length, s [ours]."""
    max_steps: int = 400
    """Episode limit in steps [ours]."""
    vehicle_radius: float = 1.0
    """Vehicle disc radius, m [ours]."""

    # Obstacles (§2)
    min_obstacles: int = 4
    max_obstacles: int = 8
    min_obstacle_radius: float = 8.0
    max_obstacle_radius: float = 20.0
    start_clearance: float = 60.0
    """Obstacle surfaces stay this far from the leader's start, m [ours]."""
    vehicle_start_clearance: float = 5.0
    """An obstacle within this distance of any vehicle's start is removed, m [ours]."""
    target_clearance: float = 30.0
    """Obstacle surfaces stay this far from the target, m [ours]."""
    obstacle_gap: float = 0.0
    """Minimum gap between two obstacles, m [ours]."""
    eval_bank_size: int = 100
    """Number of layouts in the evaluation bank [ours]: layout i is drawn from seed 2i+1."""

    # Vehicles (§3)
    leader_speed: float = 10.0
    """The leader's constant speed, m/s [paper]."""
    leader_max_turn_rate: float = math.pi / 6
    """Limit of the leader's absolute turn rate, rad/s [ours]."""
    follower_max_turn_rate: float = math.pi / 3
    """Limit of the followers' absolute turn rate, rad/s [ours]."""
    follower_max_accel: float = 1.0
    """Limit of the followers' absolute acceleration, m/s^2 [paper]."""
    follower_initial_speed: float = 10.0
    """m/s [paper]."""
    follower_min_speed: float = 0.0
    follower_max_speed: float = 20.0
    initial_heading: float = math.pi / 2
    """rad, north [inferred]."""
    leader_turn_speed_fraction: float = 0.0
    """When > 0, the leader's action +-1 turns it at +-``clamp((this * follower_max_speed -
    leader_speed) / R, leader_min_turn_range, leader_max_turn_rate)``, R the episode's formation
    radius (its farthest slot from the leader), m: turning at omega moves that slot at about
    ``leader_speed + omega * R``, kept at this share of the followers' top speed. The classical
    controller's leader uses the same rule (its ``turn_speed_fraction``) [ours; 0: the leader's
    full turn rate, SPEC.md §3]."""
    leader_min_turn_range: float = 0.05
    """Floor of that formation-aware turn range, rad/s [ours]."""
    leader_turn_range_clips: bool = False
    """How the formation-aware turn range applies: False scales the action (+-1 is the range);
    True keeps +-1 at leader_max_turn_rate and clips the turn rate to the range, so that small
    commands turn the leader alike in every formation [ours]."""
    leader_slot_accel: float = 0.0
    """When > 0, the leader's turn rate changes by at most ``this / R`` rad/s per second (R the
    episode's formation radius, m): a change of turn rate accelerates the farthest slot
    sideways by about ``R`` times it, so this bounds that slot's acceleration, m/s^2; the
    action then sets the turn rate the leader steers toward [ours; 0: SPEC.md §3, any turn
    rate at any step]."""
    follower_parent_turn_speed: float = 0.0
    """When > 0, a follower with followers of its own turns at most ``this / r`` rad/s, r the
    largest distance from it to one of its descendants' slots in the episode's formation (m;
    :func:`~formation.tree.subtree_radius`): its heading swings move those slots at about
    omega r, kept under this speed, m/s. The action still maps +-1 to +-follower_max_turn_rate
    and is clipped to the cap, so that small commands turn every follower alike. A follower
    without followers (every follower of paper-3) keeps follower_max_turn_rate. The classical
    controller caps itself the same way, 20 m/s by default (its ``parent_turn_speed``) [ours; 0:
    SPEC.md §3, every follower's full turn rate]."""

    # Sensing (§5)
    sensing_range: float = 100.0
    """m [ours]."""
    num_sensed_obstacles: int = 4
    num_sensed_neighbours: int = 2
    slot_error_scale: float = 0.0
    """When > 0, followers also see tanh(slot error in body frame / this), m: a fine-grained
    view of small errors that the error / d features barely resolve [ours]."""
    slot_error_wide_scale: float = 0.0
    """When > 0, followers also see tanh(slot error in body frame / this), last in their
    observation: errors of tens of metres in metres, not as the share of d that the error / d
    features give (a follower 80 m from its parent and 30 m behind its slot reads 0.375
    there), m [ours]."""
    leader_sees_half_width: bool = False
    """Append the formation's half-width / sensing_range to the leader's observation [ours]."""
    leader_sees_radius: bool = False
    """Append the formation's radius (the farthest nominal slot from the leader) /
    sensing_range to the leader's observation, after the half-width [ours]."""
    leader_sees_turn_range: bool = False
    """Append the leader's turn range / leader_max_turn_rate (1 unless
    leader_turn_speed_fraction is set) to its observation, after the radius [ours]."""
    leader_sees_turn_rate: bool = False
    """Append the leader's current turn rate / its turn range to its observation, last [ours]."""
    follower_sees_turn_rate: bool = False
    """Append the follower's own current turn rate / follower_max_turn_rate to its observation,
    last [ours]."""
    follower_sees_slot_velocity: bool = False
    """Append the velocity of the follower's slot relative to its own, in its body frame /
    follower_max_speed, last: the slot moves with its parent's velocity plus the parent's turn
    rate times the slot offset (which a follower that knows its slot's distance and bearing can
    compute), so a follower need not infer from its parent's motion how fast its own slot moves
    [ours]."""
    slot_velocity_swing_cap: float = 0.0
    """With ``follower_sees_slot_velocity``: the part of the seen slot velocity that the
    parent's turn gives (turn rate times slot distance) is clipped to ±this, m/s, as the
    classical followers cap their feed-forward, so that a parent's one-step turn pulse does not
    show as a fast slot; 0: not clipped [ours]."""
    follower_slot_clearance: float = 0.0
    """When > 0, a follower whose slot lies inside a sensed obstacle disc, or within
    ``vehicle_radius`` + this of its surface, tracks that slot pushed out of the disc to that
    gap (radially, or as ``follower_slot_push_across`` says): its observation's slot error and
    its ``formation`` and ``in_slot`` terms use the pushed slot, in training and in evaluation
    alike. The env's ``("followers", "slot")`` and ``("followers", "slot_error")``, and so
    every metric, keep the formation's own slot, m [ours; 0: SPEC.md §5 and §7 as written]."""
    follower_slot_push_across: bool = False
    """With ``follower_slot_clearance``: push the slot out across its parent's heading (to the
    side of the disc's centre it lies on) instead of radially, so that a slot that runs
    through a disc slides round its edge on that side and never jumps to the far side [ours]."""
    follower_near_field_scale: float = 0.0
    """When > 0, followers also see, last in their observation, ``exp(-gap / this)`` for each
    sensed obstacle (gap: from the follower's disc to the obstacle's surface) and for each
    sensed vehicle (gap: between the two vehicles' discs), nearest first, 0 where nothing is
    sensed: a fine-grained view of the last metres before a contact that the / sensing_range
    features barely resolve, m [ours; 0: SPEC.md §5 as written]."""
    follower_sees_walls: bool = False
    """Followers also sense the map's edge, last in their observation: for the nearest vertical
    and the nearest horizontal edge, the nearest point of that edge in the body frame / range
    and its distance / range ((0, 0, 1) when farther than the range) [ours]."""

    # Training formations [ours]: all off by default, and always off in evaluation
    # (:meth:`EnvConfig.evaluation`)
    formation_scale_min: float = 1.0
    """Every episode scales all slot distances of an env by a factor drawn uniformly from
    [formation_scale_min, formation_scale_max] [ours; 1, 1: the formation as given]."""
    formation_scale_max: float = 1.0
    bearing_jitter: float = 0.0
    """Every episode adds an offset drawn uniformly from [-this, this] rad to each follower's
    slot bearing (kept only where no two slots come closer than the formation's
    min_separation) [ours]."""
    leader_width_scale_max: float = 1.0
    """Every episode multiplies the half-width and the radius the leader works with (what it
    sees of them, its clearance term, its turn range) by a factor drawn uniformly from [1,
    this], the followers' slots unchanged: the leader practises the clearance and the turn
    range of formations wider than the training formation (training only) [ours; 1: off]."""
    start_jitter: float = 0.0
    """Every episode moves each follower's start (the formation shrunk by ``start_scale``) by an
    offset drawn uniformly from a disc of radius this times its slot distance, m per m: the
    followers start off their slots in every direction, behind as well as ahead, as the
    deep followers of a large formation find themselves when their parents move. An env
    where two vehicles would start closer than ``min_separation`` (or than they start
    without the offsets, if closer) keeps the starts without the offsets [ours]."""
    extra_training_obstacles: int = 0
    """Every random layout has this many more discs than [min_obstacles, max_obstacles], drawn
    the same way, so that followers far from the leader's path meet obstacles in training; the
    evaluation and validation banks never have them [ours]."""
    follower_only_obstacles: int = 0
    """Every random layout also has this many discs (drawn the same way, last in
    ``env.obstacles``) that only the followers sense. A follower that comes into contact with
    one pays the collision penalty once, and nothing ends; the leader's sensors, collision
    tests and rewards ignore them. The followers so meet obstacles that the leader's path does
    not clear while the leader's task, episodes included, stays as it is; never in evaluation.
    The classical controller, which reads every disc of ``env.obstacles``, treats them as
    ordinary ones [ours]."""
    follower_only_on_paths: int = 0
    """This many of the follower-only discs are centred on a follower's slot line instead of
    anywhere: a point drawn uniformly from the middle 70 % of the straight line from the
    leader's start to the target, shifted by a random follower's slot offset (the episode's
    formation, facing the target) and by up to one disc radius across the line. The followers
    so meet discs that their slots run into, as the outer slots of a wide formation do [ours]."""

    # Rewards (§7)
    goal_reward: float = 100.0
    collision_penalty: float = 100.0
    leader_steering_weight: float = 0.0
    """Weight of the leader's -(omega / omega_max)^2 term [ours; 0: SPEC.md §7 as written]."""
    leader_clearance_weight: float = 0.0
    """Weight of the leader's clearance term, -w * clamp(1 - s / c, 0, 1), where s is the
    leader's distance to the nearest obstacle surface and c the formation's half-width +
    vehicle_radius + leader_clearance_margin: room for the outer followers [ours; 0: SPEC.md
    §7 as written]."""
    leader_clearance_margin: float = 6.0
    """m [ours]."""
    leader_turn_weight: float = 0.0
    """Weight of the leader's formation-aware turn term, ``-w * max(abs(omega) * R / (v_max -
    v) - 1, 0)^2``: turning at omega moves a slot R m away at about ``v + omega * R``, which
    followers can match only up to follower_max_speed [ours; 0: SPEC.md §7 as written]."""
    leader_turn_change_weight: float = 0.0
    """Weight of the leader's ``turn_change`` term, ``-w * ((omega_t - omega_{t-1}) / (2 *
    leader_max_turn_rate))^2``: steering back and forth every step swings every slot sideways
    [ours; 0: SPEC.md §7 as written]."""
    leader_turn_change_free_distance: float = 0.0
    """When > 0, the ``turn_change`` term fades out near obstacles: it is multiplied by
    ``clamp((s - c) / this, 0, 1)``, s and c as in the clearance term, m. Steering back and
    forth costs the full weight in open space, and turning away from an obstacle costs
    nothing [ours; 0: the full weight everywhere]."""
    leader_formation_weight: float = 0.0
    """Weight of the leader's ``formation`` term, ``w`` times the mean of its followers'
    ``formation`` terms, ``-w * mean_j min(|e_j| / d_j, formation_error_cap)``: the leader pays
    for the slot error its path causes (a turn swings every slot, a path near a disc puts slots
    in it), which it cannot see but its turns and clearances predict [ours; 0: SPEC.md §7 as
    written]."""
    leader_turn_change_per_range: bool = False
    """True measures the ``turn_change`` term's change of turn rate against twice the episode's
    turn range (:meth:`leader_turn_range`) instead of twice leader_max_turn_rate: the same cost
    per unit of action whatever the formation's radius, so that a wide training formation,
    whose range is a fraction of the limit, pays for jerks as a narrow one does [ours; False:
    the limit]."""
    follower_clearance_weight: float = 0.0
    """Weight of the followers' clearance term, ``-w * clamp(1 - g / follower_clearance_distance,
    0, 1)``, g the gap between the follower's disc and the nearest obstacle surface:
    a penalty before the contact, which followers behind a leader that clears their formation
    seldom meet [ours; 0: SPEC.md §7 as written]."""
    follower_turn_change_weight: float = 0.0
    """Weight of the followers' ``turn_change`` term, ``-w * ((omega_t - omega_{t-1}) / (2 *
    follower_max_turn_rate))^2``: a follower's slot turns with its parent's heading, so a
    parent that steers back and forth swings its followers' slots, d m out, from step to step
    [ours; 0: SPEC.md §7 as written]."""
    follower_clearance_distance: float = 10.0
    """m, the gap at which the followers' clearance term starts (one step at the followers'
    top speed) [ours]."""
    formation_error_cap: float = 2.0
    heading_weight: float = 0.1
    in_slot_bonus: float = 0.1
    in_slot_radius: float = 1.0
    """m."""

    def __post_init__(self) -> None:
        for f in dataclasses.fields(self):
            value = getattr(self, f.name)
            if f.type == "float" and (
                isinstance(value, bool) or not isinstance(value, int | float)
            ):
                raise TypeError(f"EnvConfig.{f.name} must be a number, got {value!r}")
            if f.type == "int" and (isinstance(value, bool) or not isinstance(value, int)):
                raise TypeError(f"EnvConfig.{f.name} must be an integer, got {value!r}")
            if f.type == "bool" and not isinstance(value, bool):
                raise TypeError(f"EnvConfig.{f.name} must be true or false, got {value!r}")
        checks = [
            (self.dt > 0, "dt must be > 0"),
            (self.max_steps >= 1, "max_steps must be >= 1"),
            (self.map_half_size > 0, "map_half_size must be > 0"),
            (
                0 <= self.min_obstacles <= self.max_obstacles,
                "need 0 <= min_obstacles <= max_obstacles",
            ),
            (
                0 < self.min_obstacle_radius <= self.max_obstacle_radius,
                "need 0 < min_obstacle_radius <= max_obstacle_radius",
            ),
            (self.sensing_range > 0, "sensing_range must be > 0"),
            (self.num_sensed_obstacles >= 1, "num_sensed_obstacles must be >= 1"),
            (self.num_sensed_neighbours >= 1, "num_sensed_neighbours must be >= 1"),
            (self.follower_min_speed <= self.follower_max_speed, "need min speed <= max speed"),
            (self.vehicle_radius > 0, "vehicle_radius must be > 0"),
            (
                0 < self.formation_scale_min <= self.formation_scale_max,
                "need 0 < formation_scale_min <= formation_scale_max",
            ),
            (0 <= self.bearing_jitter < math.pi / 2, "need 0 <= bearing_jitter < pi/2"),
            (0 <= self.start_jitter <= 1, "need 0 <= start_jitter <= 1"),
            (self.extra_training_obstacles >= 0, "extra_training_obstacles must be >= 0"),
            (self.follower_only_obstacles >= 0, "follower_only_obstacles must be >= 0"),
            (
                0 <= self.follower_only_on_paths <= self.follower_only_obstacles,
                "need 0 <= follower_only_on_paths <= follower_only_obstacles",
            ),
            (self.leader_clearance_weight >= 0, "leader_clearance_weight must be >= 0"),
            (self.leader_formation_weight >= 0, "leader_formation_weight must be >= 0"),
            (self.leader_clearance_margin >= 0, "leader_clearance_margin must be >= 0"),
            (self.follower_clearance_weight >= 0, "follower_clearance_weight must be >= 0"),
            (self.follower_slot_clearance >= 0, "follower_slot_clearance must be >= 0"),
            (self.slot_velocity_swing_cap >= 0, "slot_velocity_swing_cap must be >= 0"),
            (self.follower_near_field_scale >= 0, "follower_near_field_scale must be >= 0"),
            (self.slot_error_wide_scale >= 0, "slot_error_wide_scale must be >= 0"),
            (
                self.follower_slot_clearance > 0 or not self.follower_slot_push_across,
                "follower_slot_push_across needs follower_slot_clearance > 0",
            ),
            (self.leader_width_scale_max >= 1, "leader_width_scale_max must be >= 1"),
            (self.follower_clearance_distance > 0, "follower_clearance_distance must be > 0"),
            (self.leader_turn_weight >= 0, "leader_turn_weight must be >= 0"),
            (self.leader_turn_change_weight >= 0, "leader_turn_change_weight must be >= 0"),
            (self.follower_turn_change_weight >= 0, "follower_turn_change_weight must be >= 0"),
            (
                self.leader_turn_change_free_distance >= 0,
                "leader_turn_change_free_distance must be >= 0",
            ),
            (
                self.leader_turn_speed_fraction == 0
                or self.leader_turn_speed_fraction * self.follower_max_speed > self.leader_speed,
                "leader_turn_speed_fraction must be 0 (off) or leave the followers a speed "
                "margin: leader_turn_speed_fraction * follower_max_speed > leader_speed",
            ),
            (self.leader_slot_accel >= 0, "leader_slot_accel must be >= 0"),
            (self.follower_parent_turn_speed >= 0, "follower_parent_turn_speed must be >= 0"),
            (
                0 < self.leader_min_turn_range <= self.leader_max_turn_rate,
                "need 0 < leader_min_turn_range <= leader_max_turn_rate",
            ),
        ]
        for ok, message in checks:
            if not ok:
                raise ValueError(f"EnvConfig: {message}")

    @classmethod
    def from_dict(cls, data: dict) -> EnvConfig:
        """Builds a config from a mapping; an unknown key raises ``TypeError`` naming it."""
        return cls().replace(**dict(data))

    def replace(self, **changes) -> EnvConfig:
        """A copy with some fields changed; an unknown name raises ``TypeError`` naming it."""
        names = {f.name for f in dataclasses.fields(self)}
        unknown = sorted(set(changes) - names)
        if unknown:
            raise TypeError(
                f"unknown EnvConfig key(s) {unknown}; known keys: {', '.join(sorted(names))}"
            )
        for key in ("target", "leader_start"):
            if key in changes:
                value = tuple(float(v) for v in changes[key])
                if len(value) != 2:
                    raise TypeError(f"EnvConfig.{key} must be a pair (x, y), got {changes[key]!r}")
                changes[key] = value
        for f in dataclasses.fields(self):
            value = changes.get(f.name)
            if f.type == "float" and isinstance(value, int) and not isinstance(value, bool):
                changes[f.name] = float(value)
        return dataclasses.replace(self, **changes)

    @property
    def layout_size(self) -> int:
        """Disc entries of a random layout: ``max_obstacles + extra_training_obstacles``."""
        return self.max_obstacles + self.extra_training_obstacles

    @property
    def randomizes_formation(self) -> bool:
        """Whether episodes draw a scaled / jittered version of the formation, its starts or the
        leader's width."""
        return (
            self.formation_scale_min != 1.0
            or self.formation_scale_max != 1.0
            or self.bearing_jitter != 0.0
            or self.start_jitter != 0.0
            or self.leader_width_scale_max != 1.0
        )

    def leader_turn_range(self, radius: torch.Tensor) -> torch.Tensor:
        """The leader's turn rate at action +-1, rad/s, for formations of radius ``radius`` (m,
        any shape): ``leader_max_turn_rate`` unless ``leader_turn_speed_fraction`` is set."""
        full = torch.full_like(radius, self.leader_max_turn_rate)
        if self.leader_turn_speed_fraction == 0:
            return full
        spare = self.leader_turn_speed_fraction * self.follower_max_speed - self.leader_speed
        aware = spare / radius.clamp_min(1e-6)
        return aware.clamp(self.leader_min_turn_range, self.leader_max_turn_rate)

    def leader_action_scale(self, radius: torch.Tensor) -> torch.Tensor:
        """The leader's turn rate per unit of action, rad/s (before the clip to
        :meth:`leader_turn_range`), for formations of radius ``radius`` (m, any shape)."""
        if self.leader_turn_range_clips:
            return torch.full_like(radius, self.leader_max_turn_rate)
        return self.leader_turn_range(radius)

    def evaluation(self) -> EnvConfig:
        """This config with the training-only randomisation off: evaluations and validations
        always use the formation exactly as given, on layouts without extra or follower-only
        obstacles."""
        return self.replace(
            formation_scale_min=1.0,
            formation_scale_max=1.0,
            bearing_jitter=0.0,
            start_jitter=0.0,
            leader_width_scale_max=1.0,
            extra_training_obstacles=0,
            follower_only_obstacles=0,
            follower_only_on_paths=0,
        )

    def full_leader_steering(self) -> EnvConfig:
        """This config with the formation-aware leader steering options off
        (``leader_turn_speed_fraction``, ``leader_slot_accel``): the physics the classical
        controller is compared in, since its leader has its own formation-aware limits and
        takes the full turn rate when an obstacle needs it."""
        return self.replace(leader_turn_speed_fraction=0.0, leader_slot_accel=0.0)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self)
