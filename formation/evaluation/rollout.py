"""Running episodes: every bank episode of an evaluation at once (:func:`run_episodes`), or one
episode's full state history for the pictures (:func:`record_episode`).

Both run a policy deterministically (``ExplorationType.DETERMINISTIC``) under
``torch.no_grad()`` on a :class:`~formation.sim.env.FormationEnv`; the environments and the
vehicles are tensor dimensions, the only Python loop runs over time steps.
"""

from __future__ import annotations

from collections.abc import Mapping

import numpy as np
import torch
from torchrl.envs.utils import ExplorationType, set_exploration_type

from formation.config import EnvConfig
from formation.control.shield import shielded
from formation.evaluation.policies import resolve_policy, spec_env_config
from formation.sim.env import FormationEnv
from formation.sim.events import Event
from formation.sim.layouts import INACTIVE

__all__ = ["run_episodes", "record_episode", "active_discs"]

GROUPS = ("leader", "followers")


def active_discs(obstacles) -> np.ndarray:
    """The real discs of a layout ``(M, 3)`` ``(x, y, r)``, m: the inactive padding (radius 0,
    far away) removed. Accepts a tensor or an array."""
    if isinstance(obstacles, torch.Tensor):
        obstacles = obstacles.detach().cpu().numpy()
    obstacles = np.asarray(obstacles, dtype=np.float32).reshape(-1, 3)
    keep = (obstacles[:, 2] > 0) & (np.abs(obstacles[:, :2]).max(-1) < INACTIVE / 2)
    return obstacles[keep]


def _np(x: torch.Tensor) -> np.ndarray:
    return x.detach().cpu().numpy()


def run_episodes(policy, env: FormationEnv) -> dict[str, torch.Tensor]:
    """One episode per env of ``env``, all at once; later episodes are never started.

    A finished env keeps being stepped (masked out) until every env has finished: its actions
    are set to zero and the policy sees it ``done`` (a shield skips it).

    Args:
        policy: ``td -> td`` writing both groups' actions.
        env: the envs, reset here.

    Returns:
        Per-step records stacked ``[T, B, ...]`` (the state after each step): ``slot_error``
        ``[T, B, N]`` (m), ``leader_position`` ``[T, B, 2]`` (m), ``leader_reward`` ``[T, B,
        1]``, ``follower_reward`` ``[T, B, N]``, and ``"<group>/<term>"`` for every reward
        term; the first-episode mask ``alive`` ``[T, B]``; ``length`` ``[B]`` (steps of the
        first episode), ``event`` ``[B]`` (its root event code, 0 if unfinished),
        ``finished`` ``[B]`` and ``start`` ``[B, 2]`` (the leader's start, m). With failures
        (``config.disturbances.failures``) also ``failed`` ``[T, B, N]`` (the followers out
        after each step) and ``failed_hit`` ``[T, B]`` (a vehicle came into contact with a
        failed one at that step).
    """
    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        return _run_episodes(policy, env)


def _run_episodes(policy, env: FormationEnv) -> dict[str, torch.Tensor]:
    b, dev = env.num_envs, env.device
    td = env.reset()
    start = td["leader", "position"][:, 0].clone()  # (B, 2)
    finished = torch.zeros(b, dtype=torch.bool, device=dev)
    length = torch.zeros(b, dtype=torch.int64, device=dev)
    end_event = torch.zeros(b, dtype=torch.int64, device=dev)
    rec: dict[str, list[torch.Tensor]] = {
        "slot_error": [],
        "leader_position": [],
        "leader_reward": [],
        "follower_reward": [],
    }
    terms = {g: {k: [] for k in td[g, "reward_terms"].keys(include_nested=False)} for g in GROUPS}
    faults = env.config.disturbances.failures > 0
    if faults:
        rec["failed"], rec["failed_hit"] = [], []
    for _ in range(env.config.world.max_steps):
        td = policy(td)
        if finished.any():  # a finished env keeps stepping (masked out): keep its actions sane
            for g in GROUPS:
                a = td.get((g, "action"))
                keep = finished.view(-1, *([1] * (a.ndim - 1)))
                td.set((g, "action"), torch.where(keep, torch.zeros_like(a), a))
        nxt = env.step(td).get("next")
        rec["slot_error"].append(nxt["followers", "slot_error"][..., 0])
        rec["leader_position"].append(nxt["leader", "position"][:, 0])
        rec["leader_reward"].append(nxt["leader", "reward"][..., 0])
        rec["follower_reward"].append(nxt["followers", "reward"][..., 0])
        if faults:
            failed = env.failed[:, 1:].clone()
            rec["failed"].append(failed)
            hit = (nxt["followers", "event"][..., 0] == Event.VEHICLE) & failed
            rec["failed_hit"].append(hit.any(-1))
        for g in GROUPS:
            for k in terms[g]:
                terms[g][k].append(nxt[g, "reward_terms", k][..., 0])
        done = nxt["done"].view(b)
        new = done & ~finished
        end_event = torch.where(new, nxt["event"].view(b), end_event)
        length = length + (~finished).long()
        finished = finished | done
        if bool(finished.all()):
            break
        td = nxt
        # a finished env keeps stepping: mark it done for the policy (a shield skips it)
        td.set("done", finished.view_as(td["done"]))
    steps = len(rec["slot_error"])
    out = {k: torch.stack(v) for k, v in rec.items()}
    for g in GROUPS:
        for k, v in terms[g].items():
            out[f"{g}/{k}"] = torch.stack(v)
    out["alive"] = torch.arange(steps, device=dev).unsqueeze(1) < length.unsqueeze(0)
    out["length"] = length
    out["event"] = torch.where(finished, end_event, torch.zeros_like(end_event))
    out["finished"] = finished
    out["start"] = start
    return out


def record_episode(
    policy,
    env_kwargs: Mapping | None = None,
    layout: int = 0,
    max_steps: int | None = None,
    shield: bool | Mapping | None = None,
) -> dict:
    """Runs one episode of one formation and returns its full state history.

    Args:
        policy: a TorchRL policy module (``td -> td``), ``"classical"`` or a checkpoint path
            (see :func:`~formation.evaluation.policies.resolve_policy`; it is resolved against
            the env built here, so a classical controller reads this env's obstacles).
        env_kwargs: keyword arguments of :class:`~formation.sim.env.FormationEnv`
            (``formation``, ``config``, ``device``, any config override, ...). ``num_envs`` is
            forced to 1; ``config`` defaults to a checkpoint's stored one (as in
            :func:`~formation.evaluation.harness.evaluate`), its training-only randomisation
            always off; when ``obstacles`` is not given, the evaluation bank's layout
            ``layout`` is used.
        layout: bank layout index (ignored when ``env_kwargs`` gives ``obstacles``).
        max_steps: stop after this many steps even if the episode has not ended (default: the
            env's ``max_steps``).
        shield: ``True`` or a mapping of :class:`~formation.control.shield.SafetyShield`
            options: the policy drives behind that safety shield.

    Returns:
        A dict of numpy arrays and scalars, ``T`` being the number of steps taken:

        - ``positions`` ``[T+1, n, 2]`` (m, world frame; the leader first, then the followers in
          the formation's order), ``headings`` ``[T+1, n]`` (rad), ``speeds`` ``[T+1, n]`` (m/s);
        - ``slots`` ``[T+1, N, 2]`` (desired follower positions, m), ``slot_errors``
          ``[T+1, N]`` (m);
        - ``events`` ``[T+1]`` the root :class:`~formation.sim.events.Event` code at each state (0
          at the reset state), ``vehicle_events`` ``[T+1, n]``; ``event`` the final root code;
        - ``time`` ``[T+1]`` (s), ``obstacles`` ``[M, 3]`` the active discs (x, y, r) in m,
          ``target`` ``[2]`` (m), ``target_radius`` (m), ``map_half_size`` (m),
          ``vehicle_radius`` (m), ``dt`` (s);
        - the tree: ``parent_index`` ``[N]`` (index into the ``n`` vehicles), ``levels`` ``[n]``
          (0 for the leader), ``names`` (list of ``n`` str), ``layout``.
    """
    kwargs = dict(env_kwargs or {})
    kwargs["num_envs"] = 1
    config = kwargs.get("config")
    if config is None:  # a checkpoint's own physics, as in evaluate()
        config = spec_env_config(policy)
    if config is not None:  # an episode of the formation as given, never a randomised one
        config = config if isinstance(config, EnvConfig) else EnvConfig.from_dict(config)
        kwargs["config"] = config.evaluation()
    if "obstacles" not in kwargs:
        kwargs["obstacles"] = "bank"
        kwargs["bank_offset"] = int(layout)
    env = FormationEnv(**kwargs)
    module = shielded(resolve_policy(policy, env), env, shield)
    limit = env.config.world.max_steps if max_steps is None else int(max_steps)

    keys = ("position", "heading", "speed", "event")
    hist: dict[str, list[np.ndarray]] = {k: [] for k in (*keys, "slot", "slot_error", "root")}

    def record(td) -> None:
        for k in keys:
            both = torch.cat((td["leader", k], td["followers", k]), dim=-2)[0]
            hist[k].append(_np(both))
        hist["slot"].append(_np(td["followers", "slot"][0]))
        hist["slot_error"].append(_np(td["followers", "slot_error"][0, :, 0]))
        hist["root"].append(int(td["event"][0, 0]))

    with torch.no_grad(), set_exploration_type(ExplorationType.DETERMINISTIC):
        td = env.reset()
        record(td)
        for _ in range(limit):
            td = env.step(module(td)).get("next")
            record(td)
            if bool(td["done"].any()):
                break

    tree = env.formation
    levels = np.concatenate(([0], _np(tree.levels)))
    events = np.asarray(hist["root"], dtype=np.int64)
    return {
        "positions": np.stack(hist["position"]).astype(np.float32),
        "headings": np.stack(hist["heading"])[..., 0].astype(np.float32),
        "speeds": np.stack(hist["speed"])[..., 0].astype(np.float32),
        "slots": np.stack(hist["slot"]).astype(np.float32),
        "slot_errors": np.stack(hist["slot_error"]).astype(np.float32),
        "events": events,
        "vehicle_events": np.stack(hist["event"])[..., 0].astype(np.int64),
        "event": int(events[-1]),
        "time": np.arange(len(events), dtype=np.float32) * env.config.world.dt,
        "obstacles": active_discs(env.obstacles[0]),
        "target": _np(env.target).astype(np.float32),
        "target_radius": float(env.config.world.target_radius),
        "map_half_size": float(env.config.world.map_half_size),
        "vehicle_radius": float(env.config.vehicles.vehicle_radius),
        "dt": float(env.config.world.dt),
        "parent_index": _np(tree.parent_index).astype(np.int64),
        "levels": levels.astype(np.int64),
        "names": tree.names,
        "layout": int(layout) if "bank_offset" in kwargs else None,
    }
