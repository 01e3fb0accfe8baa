"""The TensorDict a :class:`~formation.sim.env.FormationEnv` returns at a reset or a step."""

from __future__ import annotations

import torch
from tensordict import TensorDict, TensorDictBase

from formation.sim.events import Event
from formation.sim.rewards import FOLLOWER_TERMS, LEADER_TERMS

__all__ = ["pack"]


def pack(vehicle_event, root_event, terms, observations, slots, state) -> TensorDictBase:
    """The TensorDict of one reset or step of ``b`` envs.

    Args:
        vehicle_event: ``(b, n)`` int64 each vehicle's :class:`~formation.sim.events.Event`.
        root_event: ``(b,)`` int64 what ended each env's episode (``NONE``: nothing).
        terms: ``{group: {name: (b, n_group, 1)}}`` reward terms, or None at a reset (zeros,
            and no ``reward``).
        observations: ``(leader (b, 1, obs), followers (b, N, obs))``.
        slots: ``(b, N, 2)`` the followers' slots, world frame, m, and ``(b, N)`` their
            distances from the followers, m.
        state: ``(position (b, n, 2) m, heading (b, n) rad, speed (b, n) m/s, step_count
            (b,))``.
    """
    pos, heading, speed, step_count = state
    b = pos.shape[0]
    ended = root_event != Event.NONE
    own = (vehicle_event > 0) & (vehicle_event != Event.TIME_LIMIT)
    terminated = own.unsqueeze(-1)
    truncated = ended.view(b, 1, 1) & ~terminated
    done = terminated | truncated
    root_terminated = terminated.any(1)
    root_done = ended.view(b, 1)
    is_step = terms is not None
    if terms is None:
        zeros_l = torch.zeros(b, 1, 1, device=pos.device)
        zeros_f = torch.zeros(b, slots[0].shape[1], 1, device=pos.device)
        terms = {
            "leader": {k: zeros_l for k in LEADER_TERMS},
            "followers": {k: zeros_f for k in FOLLOWER_TERMS},
        }
    out = {}
    groups = (("leader", slice(0, 1)), ("followers", slice(1, None)))
    for (group, rows), obs in zip(groups, observations, strict=True):
        entries = {
            "observation": obs,
            "position": pos[:, rows],
            "heading": heading[:, rows, None],
            "speed": speed[:, rows, None],
            "event": vehicle_event[:, rows, None],
            "done": done[:, rows],
            "terminated": terminated[:, rows],
            "truncated": truncated[:, rows],
        }
        if group == "followers":
            entries["slot"] = slots[0]
            entries["slot_error"] = slots[1].unsqueeze(-1)
        if is_step:
            entries["reward"] = sum(terms[group].values())
        shape = torch.Size([b, obs.shape[1]])
        # built on the device: the outer TensorDict would otherwise move each group there again
        entries["reward_terms"] = TensorDict(terms[group], batch_size=shape, device=pos.device)
        out[group] = TensorDict(entries, batch_size=shape, device=pos.device)
    out["event"] = root_event.view(b, 1)
    out["step_count"] = step_count.view(b, 1)
    out["done"] = root_done
    out["terminated"] = root_terminated
    out["truncated"] = root_done & ~root_terminated
    return TensorDict(out, batch_size=torch.Size([b]), device=pos.device)
