"""The PettingZoo view and the native FormationEnv are the same simulator: show that they agree.

A policy (a recipe checkpoint, or a freshly initialised one from a fixed torch seed) reads the
PettingZoo view's per-agent observations; its actions drive both the view and a native
``FormationEnv(num_envs=1)`` built with the same seed. With a checkpoint, both envs are built in
its physics (:func:`formation.models.env_from_checkpoint`: its observation options, training
randomisation off), for any formation. At every step the observations, rewards,
terminations, truncations and vehicle positions of the two must be identical (bit for bit: the
view only converts tensors to numpy and back). Two episodes are run: the first after
``reset(seed=...)``, the second after a plain ``reset()``, which must continue both generators
in the same way.

Usage::

    python examples/pettingzoo_interop.py                          # fresh policy, paper-3
    python examples/pettingzoo_interop.py --formation paper-9 --seed 7
    python examples/pettingzoo_interop.py --checkpoint <run>/checkpoint.pt --formation paper-9

Exits with status 1 (and says where) on the first mismatch, 0 when everything matches.
"""

from __future__ import annotations

import argparse
import sys

import numpy as np
import torch
from tensordict import TensorDict

from formation import FormationEnv
from formation.models import env_from_checkpoint, load_policy, make_policy
from formation.views.pettingzoo import FormationParallelEnv


def _env(checkpoint: str | None, formation: str, seed: int) -> FormationEnv:
    if checkpoint:
        return env_from_checkpoint(checkpoint, formation, num_envs=1, seed=seed)
    return FormationEnv(formation, num_envs=1, seed=seed)


def _policy(checkpoint: str | None, env: FormationEnv, torch_seed: int):
    if checkpoint:
        return load_policy(checkpoint, env)
    torch.manual_seed(torch_seed)  # a fixed, freshly initialised policy
    return make_policy(env)


def _policy_input(view: FormationParallelEnv, obs: dict) -> TensorDict:
    leader = torch.as_tensor(obs["leader_0"]).view(1, 1, -1)
    followers = torch.stack([torch.as_tensor(obs[a]) for a in view.possible_agents[1:]])
    return TensorDict(
        {"leader": {"observation": leader}, "followers": {"observation": followers[None]}},
        batch_size=[1],
    )


def _native_numbers(view: FormationParallelEnv, td: TensorDict, with_step: bool) -> dict:
    """The native env's numbers in the view's per-agent layout."""
    out = {"obs": {}, "position": {}, "reward": {}, "terminated": {}, "truncated": {}}
    for group, agents in (
        ("leader", view.possible_agents[:1]),
        ("followers", view.possible_agents[1:]),
    ):
        for i, a in enumerate(agents):
            out["obs"][a] = td[group, "observation"][0, i].numpy()
            out["position"][a] = td[group, "position"][0, i].numpy()
            if with_step:
                out["reward"][a] = float(td[group, "reward"][0, i, 0])
                out["terminated"][a] = bool(td[group, "terminated"][0, i, 0])
                out["truncated"][a] = bool(td[group, "truncated"][0, i, 0])
    return out


def _compare(where: str, view_numbers: dict, native: dict) -> list[str]:
    problems = []
    for key, theirs in native.items():
        for agent, value in theirs.items():
            mine = view_numbers[key][agent]
            if not np.array_equal(np.asarray(mine), np.asarray(value)):
                diff = np.abs(np.asarray(mine, float) - np.asarray(value, float)).max()
                problems.append(f"{where}: {key} of {agent} differs (max |diff| {diff:.3g})")
    return problems


def run(
    checkpoint: str | None = None,
    formation: str = "paper-3",
    seed: int = 0,
    torch_seed: int = 0,
    episodes: int = 2,
    verbose: bool = True,
) -> list[str]:
    """Runs the comparison; returns the list of mismatches (empty: everything agreed)."""
    torch.set_num_threads(1)
    native = _env(checkpoint, formation, seed)
    view = FormationParallelEnv(env=_env(checkpoint, formation, seed))
    policy = _policy(checkpoint, native, torch_seed)
    source = checkpoint or f"fresh policy (torch seed {torch_seed})"
    if verbose:
        print(f"{formation}: {len(view.possible_agents)} agents, seed {seed}, {source}")
    problems: list[str] = []
    with torch.no_grad():
        for episode in range(episodes):
            first = episode == 0
            if first:
                native.set_seed(seed)
            td = native.reset()
            obs, infos = view.reset(seed=seed if first else None)
            positions = {a: infos[a]["position"] for a in view.possible_agents}
            problems += _compare(
                f"episode {episode} reset",
                {"obs": obs, "position": positions},
                _native_numbers(view, td, with_step=False),
            )
            returns = dict.fromkeys(view.possible_agents, 0.0)
            steps = 0
            while view.agents and not problems:
                acted = policy(_policy_input(view, obs))
                leader_action = acted["leader", "action"]
                follower_action = acted["followers", "action"]
                actions = {"leader_0": leader_action[0, 0].numpy()}
                for i, a in enumerate(view.possible_agents[1:]):
                    actions[a] = follower_action[0, i].numpy()
                obs, rew, term, trunc, infos = view.step(actions)
                td.set(("leader", "action"), leader_action.clone())
                td.set(("followers", "action"), follower_action.clone())
                td = native.step(td).get("next")
                steps += 1
                mine = {
                    "obs": obs,
                    "position": {a: infos[a]["position"] for a in obs},
                    "reward": rew,
                    "terminated": term,
                    "truncated": trunc,
                }
                problems += _compare(
                    f"episode {episode} step {steps}", mine, _native_numbers(view, td, True)
                )
                if bool(td["done"].any()) != (not view.agents):
                    problems.append(f"episode {episode} step {steps}: episode end differs")
                for a, r in rew.items():
                    returns[a] += r
            if verbose:
                event = int(td["event"][0, 0])
                lead = np.round(td["leader", "position"][0, 0].numpy(), 2).tolist()
                print(
                    f"  episode {episode}: {steps} steps, ended by event {event}, "
                    f"leader at {lead} m, returns "
                    + ", ".join(f"{a} {r:.3f}" for a, r in returns.items())
                )
            if problems:
                break
    return problems


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--checkpoint", default=None, help="recipe checkpoint (.pt)")
    parser.add_argument("--formation", default="paper-3", help="preset or formation file")
    parser.add_argument("--seed", type=int, default=0, help="env seed")
    parser.add_argument("--torch-seed", type=int, default=0, help="seed of a fresh policy")
    parser.add_argument("--episodes", type=int, default=2)
    args = parser.parse_args(argv)
    problems = run(args.checkpoint, args.formation, args.seed, args.torch_seed, args.episodes)
    if problems:
        print("MISMATCH between the PettingZoo view and the native env:")
        for p in problems[:20]:
            print("  " + p)
        return 1
    print(
        "OK: the PettingZoo view and the native env agree (observations, rewards, "
        "terminations, truncations, positions) at every step"
    )
    return 0


if __name__ == "__main__":
    sys.exit(main())
