"""A safety shield: an execution-time filter of any policy's actions against collisions.

Every vehicle keeps its policy's action unless holding that action for ``horizon_steps`` steps
would bring it within ``margin`` of a contact: with a disc it senses (surface within
``sensing_range``), with the map's edge, or with a vehicle it senses (within ``sensing_range``)
extrapolated at that vehicle's current velocity. Then it takes, among a fixed set of candidate
actions held the same way (``turn_candidates`` turn actions evenly spread over [-1, 1], each
with the policy's acceleration and with full braking), the one nearest its policy's action that
stays clear, or the clearest when none does. Each vehicle decides on what it senses of the world
(its own state, the discs and the vehicles within range, their current velocities), never on
another vehicle's action, so execution stays distributed; the policy's weights are untouched.

The checks use the env's own kinematics and action mapping
(:meth:`~formation.sim.env.FormationEnv.action_controls`,
:func:`~formation.sim.dynamics.unicycle_step`) and its collision geometry (``docs/task.md``,
*Collisions*): a contact is a disc surface nearer than ``vehicle_radius``, a vehicle nearer
than twice that, or a position beyond ``map_half_size - vehicle_radius``, on the chords between
the predicted states as well as at them. Candidates, vehicles and envs are tensor dimensions;
the only loop runs over the ``horizon_steps`` steps.
"""

from __future__ import annotations

import math
from collections.abc import Mapping

import torch
from tensordict import TensorDictBase

from formation.config import EnvConfig, Vehicles
from formation.sim.dynamics import unicycle_step
from formation.sim.env import FormationEnv
from formation.sim.geometry import (
    closest_approach_distance_sq,
    planar_norm,
    segment_point_distance_sq,
)

__all__ = ["SafetyShield", "check_shield_options", "shield_refusal", "shielded"]


def check_shield_options(
    *,
    horizon_steps: int = 3,
    leader_turn_angle: float = 0.6,
    margin: float = 3.0,
    turn_candidates: int = 9,
) -> dict:
    """The :class:`SafetyShield` options, checked (its arguments but the policy and the env).

    Returns:
        The options as a dict.

    Raises:
        ValueError: naming the first bad option.
    """

    def is_int(x) -> bool:
        return isinstance(x, int) and not isinstance(x, bool)

    def is_number(x) -> bool:
        return isinstance(x, int | float) and not isinstance(x, bool) and math.isfinite(x)

    if not is_int(horizon_steps) or horizon_steps < 1:
        raise ValueError(f"horizon_steps must be an integer >= 1, got {horizon_steps!r}")
    if not is_number(leader_turn_angle) or leader_turn_angle <= 0:
        raise ValueError(f"leader_turn_angle must be a number > 0 (rad), got {leader_turn_angle!r}")
    if not is_number(margin) or margin < 0:
        raise ValueError(f"margin must be a finite number >= 0 (m), got {margin!r}")
    if not is_int(turn_candidates) or turn_candidates < 2:
        raise ValueError(f"turn_candidates must be an integer >= 2, got {turn_candidates!r}")
    return {
        "horizon_steps": horizon_steps,
        "leader_turn_angle": float(leader_turn_angle),
        "margin": float(margin),
        "turn_candidates": turn_candidates,
    }


def speed_limits(vehicles: Vehicles, n: int, device=None) -> tuple[torch.Tensor, torch.Tensor]:
    """``(n,)`` each vehicle's least and greatest speed, m/s, the leader first (its speed is
    constant): the env's clip of a step's speed (``docs/task.md``, *Vehicles and kinematics*)."""
    v_min = torch.full((n,), vehicles.follower_min_speed, device=device)
    v_max = torch.full((n,), vehicles.follower_max_speed, device=device)
    v_min[0] = v_max[0] = vehicles.leader_speed
    return v_min, v_max


def shield_refusal(config: EnvConfig) -> str | None:
    """Why the shield cannot filter an env of ``config``, or None: it predicts each candidate
    action as applied at once, which an actuation delay breaks."""
    if config.disturbances.actuation_delay:
        return (
            "the safety shield predicts each candidate as applied at once, so it cannot filter "
            f"an env with EnvConfig.disturbances.actuation_delay = "
            f"{config.disturbances.actuation_delay}"
        )
    return None


class SafetyShield:
    """Wraps a policy ``td -> td`` of a :class:`~formation.sim.env.FormationEnv` so that its actions
    pass the shield described in the module docstring.

    Args:
        policy: writes ``("leader", "action")`` ``[B, 1, 1]`` and ``("followers", "action")``
            ``[B, N, 2]`` into the env's output TensorDict.
        env: the env the policy drives (its obstacles, turn ranges, speed limits and config).
        **options: as for :func:`check_shield_options`, whose signature holds the shield's
            defaults (the command line's ``--shield-*`` help reads them from it, and a test
            holds the recipe's ``shield`` section to them):
        horizon_steps: steps of ``env.config.world.dt`` over which each candidate is held, >= 1.
        leader_turn_angle: the leader holds its candidates long enough to turn this far at
            its turn range, rad, > 0 (at least ``horizon_steps``; its turn range shrinks with
            its formation's radius, and so does how fast it can turn away); beyond
            ``horizon_steps`` it checks the discs and the map's edge only, and no step after
            a predicted arrival at the target.
        margin: the clearance a candidate must keep beyond contact, m, >= 0.
        turn_candidates: turn actions evenly spread over [-1, 1], >= 2 (an odd count holds 0).

    Raises:
        TypeError: ``env`` is not a FormationEnv, or an option of another name.
        ValueError: a bad argument, an env with an actuation delay (the shield's prediction
            applies a candidate at once), or (when called) a NaN or infinite action from the policy,
            which the shield would otherwise replace silently.
    """

    def __init__(self, policy, env: FormationEnv, **options) -> None:
        if not isinstance(env, FormationEnv):
            raise TypeError(f"the shield needs the FormationEnv it filters for, got {env!r}")
        if (why := shield_refusal(env.config)) is not None:
            raise ValueError(why)
        opts = check_shield_options(**options)  # its defaults are the shield's
        self.policy, self.env = policy, env
        self.horizon_steps, self.margin = opts["horizon_steps"], opts["margin"]
        self.leader_turn_angle = opts["leader_turn_angle"]
        self._turns = torch.linspace(-1.0, 1.0, opts["turn_candidates"], device=env.device)
        self._v_min, self._v_max = speed_limits(env.config.vehicles, env.num_vehicles, env.device)
        self.last_override_count = 0
        """How many vehicles' own actions the last call found unsafe (each then takes the
        nearest safe candidate, or the clearest, which may be its own)."""

    # ------------------------------------------------------------------ candidates
    def _candidates(self, turn: torch.Tensor, accel: torch.Tensor):
        """``(R, K)`` turn and acceleration actions from the policy's ``(R,)``: the policy's
        first, then every turn candidate with the policy's acceleration, then every turn
        candidate braking fully."""
        r = turn.shape[0]
        grid = self._turns.expand(r, -1)
        cand_turn = torch.cat((turn.unsqueeze(-1), grid, grid), dim=-1)
        cand_accel = torch.cat(
            (accel.unsqueeze(-1).expand(r, grid.shape[-1] + 1), -torch.ones_like(grid)), dim=-1
        )
        return cand_turn, cand_accel

    def clearance(
        self,
        world: dict[str, torch.Tensor],
        env_index: torch.Tensor,
        vehicle: torch.Tensor,
        turn: torch.Tensor,
        accel: torch.Tensor,
    ) -> torch.Tensor:
        """The smallest predicted clearance beyond contact of candidate actions, m.

        Args:
            world: :meth:`sense` of the current state.
            env_index, vehicle: ``(R,)`` the env and the vehicle (0: the leader) of each row.
            turn, accel: ``(R, K)`` candidate actions of that vehicle in [-1, 1], each held
                over ``horizon_steps`` steps (the leader's: see ``leader_turn_angle``).

        Returns:
            ``(R, K)``: min over the horizon's chords of the gap to the nearest sensed disc
            surface, the map's edge and the nearest sensed vehicle, each minus the gap at which
            they would touch, m (negative: a predicted contact; ``inf``: nothing near).
        """
        cfg = self.env.config
        radius, dt = cfg.vehicles.vehicle_radius, cfg.world.dt
        k = turn.shape[1]
        full_turn = turn.new_zeros(self.env.num_envs, self.env.num_vehicles, k)
        full_accel = torch.zeros_like(full_turn)
        full_turn[env_index, vehicle] = turn
        full_accel[env_index, vehicle] = accel
        omega, acc = self.env.action_controls(full_turn, full_accel[:, 1:])
        omega, acc = omega[env_index, vehicle], acc[env_index, vehicle]  # (R, K)
        v_min = self._v_min[vehicle].unsqueeze(-1)
        v_max = self._v_max[vehicle].unsqueeze(-1)
        discs = world["discs"][env_index]  # (R, M, 3)
        disc_reach = (discs[..., 2] + radius).unsqueeze(1)  # (R, 1, M)
        sensed_disc = world["sensed_disc"][env_index, vehicle].unsqueeze(1)  # (R, 1, M)
        sensed_vehicle = world["sensed_vehicle"][env_index, vehicle].unsqueeze(1)  # (R, 1, n)
        others_at = world["position"][env_index].unsqueeze(1)  # (R, 1, n, 2)
        others_step = world["step"][env_index].unsqueeze(1)
        edge = cfg.world.map_half_size - radius

        pos = world["position"][env_index, vehicle].unsqueeze(1).expand(-1, k, 2)  # (R, K, 2)
        head = world["heading"][env_index, vehicle].unsqueeze(1).expand(-1, k)
        vel = world["speed"][env_index, vehicle].unsqueeze(1).expand(-1, k)
        worst = torch.full_like(omega, math.inf)
        leader = vehicle == 0
        horizon = torch.full_like(vehicle, self.horizon_steps)
        has_leader = bool(leader.any())
        if has_leader:
            turn_steps = self.leader_turn_angle / (self.env.turn_range[env_index, 0] * dt)
            horizon = torch.where(
                leader, turn_steps.ceil().long().clamp_min(self.horizon_steps), horizon
            )
        arrived = torch.zeros_like(worst, dtype=torch.bool)
        steps = int(horizon.max())
        for h in range(steps):
            nxt, head, vel = unicycle_step(pos, head, vel, omega, acc, dt, v_min, v_max)
            disc_gap = segment_point_distance_sq(pos, nxt, discs[..., :2]).sqrt() - disc_reach
            disc_gap = disc_gap.masked_fill(~sensed_disc, math.inf)  # (R, K, M)
            wall_gap = edge - nxt.abs().amax(-1)  # (R, K)
            step_gap = torch.minimum(disc_gap.amin(-1), wall_gap)
            if h < self.horizon_steps:  # beyond it, the others' constant velocity means little
                others_next = others_at + others_step
                rel0, rel1 = pos.unsqueeze(-2) - others_at, nxt.unsqueeze(-2) - others_next
                gap_sq = closest_approach_distance_sq(
                    rel0[..., 0], rel0[..., 1], rel1[..., 0], rel1[..., 1]
                )  # (R, K, n)
                vehicle_gap = (gap_sq.sqrt() - 2 * radius).masked_fill(~sensed_vehicle, math.inf)
                step_gap = torch.minimum(step_gap, vehicle_gap.amin(-1))
                others_at = others_next
            # beyond a row's horizon, and after the leader's predicted arrival (its episode ends
            # at the target), nothing counts
            step_gap = step_gap.masked_fill((h >= horizon).unsqueeze(-1) | arrived, math.inf)
            if has_leader:
                near = planar_norm(self.env.target - nxt) <= cfg.world.target_radius
                arrived = arrived | (near & leader.unsqueeze(-1))
            worst = torch.minimum(worst, step_gap)
            pos = nxt
        return worst

    def sense(self, tensordict: TensorDictBase) -> dict[str, torch.Tensor]:
        """What each vehicle senses of the state in an env output ``tensordict``.

        Returns:
            ``position`` ``(B, n, 2)`` (m), ``heading`` ``(B, n)`` (rad), ``speed`` ``(B, n)``
            (m/s) of every vehicle, the leader first; ``step`` ``(B, n, 2)`` each vehicle's
            displacement over one step at its current velocity (m); ``discs`` ``(B, M, 3)``;
            ``sensed_disc`` ``(B, n, M)`` the discs whose surface lies within ``sensing_range``
            of the vehicle (and that it can hit); ``sensed_vehicle`` ``(B, n, n)`` the other
            vehicles within ``sensing_range``.
        """
        env, cfg = self.env, self.env.config

        def both(key: str) -> torch.Tensor:
            return torch.cat(
                (tensordict.get(("leader", key)), tensordict.get(("followers", key))), dim=-2
            )

        position, heading, speed = both("position"), both("heading")[..., 0], both("speed")[..., 0]
        discs = env.obstacles
        surface = torch.cdist(position, discs[..., :2]) - discs[:, None, :, 2]
        sensed_disc = (surface < cfg.sensing.sensing_range) & (discs[:, None, :, 2] > 0)
        if env.leader_blind_discs is not None:
            sensed_disc &= ~env.leader_blind_discs
        n = position.shape[1]
        not_self = ~torch.eye(n, dtype=torch.bool, device=position.device)
        sensed_vehicle = (torch.cdist(position, position) < cfg.sensing.sensing_range) & not_self
        direction = torch.stack((torch.cos(heading), torch.sin(heading)), dim=-1)
        return {
            "position": position,
            "heading": heading,
            "speed": speed,
            "step": speed.unsqueeze(-1) * direction * cfg.world.dt,
            "discs": discs,
            "sensed_disc": sensed_disc,
            "sensed_vehicle": sensed_vehicle,
        }

    # ------------------------------------------------------------------ filtering
    def filter(self, tensordict: TensorDictBase) -> TensorDictBase:
        """Replaces the unsafe actions in ``tensordict`` (which holds the policy's actions).

        The policy's own actions are checked for every vehicle of the envs whose
        ``"done"`` (if present) is false; the candidates only for the vehicles whose own action
        is unsafe.
        """
        a_l = tensordict.get(("leader", "action"))
        a_f = tensordict.get(("followers", "action"))
        for name, a in (("leader", a_l), ("followers", a_f)):
            if a.numel() and not torch.isfinite(a.abs().amax()):
                raise ValueError(f"({name!r}, 'action') from the policy contains NaN or inf")
        world = self.sense(tensordict)
        like = world["position"]  # the shield computes in the env's dtype
        turn = torch.cat((a_l[..., 0], a_f[..., 0]), dim=-1).to(like).clamp(-1.0, 1.0)  # (B, n)
        accel = torch.cat((torch.zeros_like(a_l[..., 0]), a_f[..., 1]), dim=-1).to(like)
        accel = accel.clamp(-1.0, 1.0)
        rows = torch.ones_like(turn, dtype=torch.bool)
        done = tensordict.get("done", None)
        if done is not None:  # a finished episode's actions no longer matter
            rows = rows & ~done.view(-1, 1)
        env_index, vehicle = torch.nonzero(rows, as_tuple=True)
        self.last_override_count = 0
        if env_index.numel() == 0:
            return tensordict
        own_turn, own_accel = turn[env_index, vehicle], accel[env_index, vehicle]
        own = self.clearance(world, env_index, vehicle, own_turn[:, None], own_accel[:, None])[:, 0]
        unsafe = own < self.margin
        env_index, vehicle = env_index[unsafe], vehicle[unsafe]
        self.last_override_count = int(env_index.numel())
        if env_index.numel() == 0:
            return tensordict
        cand_turn, cand_accel = self._candidates(own_turn[unsafe], own_accel[unsafe])
        gap = self.clearance(world, env_index, vehicle, cand_turn, cand_accel)
        safe = gap >= self.margin
        change = (cand_turn - cand_turn[:, :1]) ** 2 + (cand_accel - cand_accel[:, :1]) ** 2
        nearest_safe = torch.where(safe, change, math.inf).argmin(-1)
        pick = torch.where(safe.any(-1), nearest_safe, gap.argmax(-1)).unsqueeze(-1)  # (R, 1)
        turn = turn.index_put((env_index, vehicle), cand_turn.gather(-1, pick)[:, 0])
        accel = accel.index_put((env_index, vehicle), cand_accel.gather(-1, pick)[:, 0])
        tensordict.set(("leader", "action"), turn[:, :1, None].to(a_l.dtype))
        followers = torch.stack((turn[:, 1:], accel[:, 1:]), -1)
        tensordict.set(("followers", "action"), followers.to(a_f.dtype))
        return tensordict

    def __call__(self, tensordict: TensorDictBase) -> TensorDictBase:
        return self.filter(self.policy(tensordict))


def shielded(policy, env: FormationEnv, shield: bool | Mapping | None):
    """``policy`` behind a :class:`SafetyShield` on ``env`` when ``shield`` is ``True`` (the
    default options) or a mapping of its options; ``policy`` itself when ``None`` or ``False``.

    Raises:
        TypeError: ``shield`` of another type.
    """
    if shield is None or shield is False:
        return policy
    if shield is True:
        return SafetyShield(policy, env)
    if isinstance(shield, Mapping):
        return SafetyShield(policy, env, **shield)
    raise TypeError(f"shield must be None, True, False or a mapping of options, got {shield!r}")
