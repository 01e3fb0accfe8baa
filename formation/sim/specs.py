"""The TorchRL specs of :class:`~formation.sim.env.FormationEnv`: per-group composites whose
observation widths come from :mod:`formation.sim.features` and whose reward-term keys come from
:mod:`formation.sim.rewards`."""

from __future__ import annotations

from collections.abc import Sequence

import torch
from torchrl.data import Bounded, Categorical, Composite, Unbounded

from formation.sim.features import observation_size
from formation.sim.rewards import FOLLOWER_TERMS, LEADER_TERMS

__all__ = ["make_specs"]


def make_specs(env) -> None:
    """Sets ``env``'s full observation, action, reward and done specs."""
    b, n_f, dev, cfg = env.num_envs, env.num_followers, env.device, env.config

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

    env.full_observation_spec = Composite(
        leader=group(1, observation_size(cfg, "leader"), {}, LEADER_TERMS),
        followers=group(
            n_f,
            observation_size(cfg, "followers"),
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
    env.full_action_spec = Composite(
        leader=Composite(action=Bounded(-1.0, 1.0, (b, 1, 1), device=dev), shape=(b, 1)),
        followers=Composite(action=Bounded(-1.0, 1.0, (b, n_f, 2), device=dev), shape=(b, n_f)),
        shape=(b,),
        device=dev,
    )
    env.full_reward_spec = Composite(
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

    env.full_done_spec = Composite(
        **flags(b),
        leader=Composite(**flags(b, 1), shape=(b, 1)),
        followers=Composite(**flags(b, n_f), shape=(b, n_f)),
        shape=(b,),
        device=dev,
    )
