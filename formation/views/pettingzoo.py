"""A PettingZoo ``ParallelEnv`` view of one formation.

The view holds a :class:`~formation.sim.env.FormationEnv` with ``num_envs=1`` (``view.sim``) and
translates between its TensorDicts and PettingZoo's per-agent dicts; nothing is simulated here.

Agents: ``leader_0`` and ``follower_0`` ... ``follower_{N-1}``, where ``follower_i`` is entry
``i`` of the env's ``followers`` group (the formation's order, :attr:`Formation.names` minus the
leader; ``view.vehicle_names`` maps agent to vehicle name).

- Spaces: ``observation_space(agent)`` is a float32 ``Box`` with finite bounds that every
  observation provably obeys (:func:`formation.views.observation_bounds`); ``action_space`` is
  ``Box(-1, 1, (1,))`` for the leader (omega) and ``Box(-1, 1, (2,))`` for followers
  (omega, a), as in the native env.
- ``terminations`` / ``truncations`` are the env's per-group ``terminated`` / ``truncated``
  (docs/task.md, *Episode end: terminated and truncated*): a vehicle is terminated only by
  its own event, every other vehicle of an episode that ended is truncated. All vehicles end
  together, and then ``agents`` becomes ``[]``.
- ``infos[agent]`` (flat, numeric, so that :class:`torchrl.envs.PettingZooWrapper` can keep
  them): ``event`` (this vehicle's :class:`~formation.sim.events.Event` code at this step),
  ``episode_event`` (the root code: what ended the episode, 0 while it runs), ``position``
  ``(2,)`` m, ``heading`` rad, ``speed`` m/s, ``reward_<term>`` for every reward term, and for
  followers ``slot_error`` (m).
- ``reset(seed=s)`` seeds the inner env's own generator (``sim.set_seed(s)``, never the global
  RNG); ``reset()`` without a seed continues from the generator's current state.
- ``render()`` (``render_mode="rgb_array"``) returns an ``[H, W, 3]`` uint8 frame;
  ``state()`` / ``state_space`` give the global state (:func:`formation.views.state_vector`).

Example::

    from formation.views.pettingzoo import parallel_env
    env = parallel_env("paper-9", render_mode="rgb_array")
    obs, infos = env.reset(seed=0)
    while env.agents:
        actions = {a: env.action_space(a).sample() for a in env.agents}
        obs, rewards, terminations, truncations, infos = env.step(actions)
    frame = env.render()
"""

from __future__ import annotations

from collections.abc import Mapping

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from pettingzoo import ParallelEnv
from tensordict import TensorDict

from formation.sim.env import FormationEnv
from formation.views import observation_bounds, state_bounds, state_vector

__all__ = ["FormationParallelEnv", "parallel_env", "LEADER", "FOLLOWER"]

LEADER = "leader"
"""Agent name prefix of the leader (``leader_0``)."""
FOLLOWER = "follower"
"""Agent name prefix of the followers (``follower_0``, ...)."""


class FormationParallelEnv(ParallelEnv):
    """PettingZoo ``ParallelEnv`` over a single-formation :class:`~formation.sim.env.FormationEnv`.

    Args:
        formation: a :class:`~formation.tree.Formation`, preset name or file (as for
            :class:`~formation.sim.env.FormationEnv`).
        obstacles, seed, config, device: passed to :class:`~formation.sim.env.FormationEnv`
            (``num_envs=1``).
        **overrides: :class:`~formation.config.EnvConfig` fields, passed on too.
        render_mode: ``None`` or ``"rgb_array"``.
        env: an existing :class:`~formation.sim.env.FormationEnv` with ``num_envs=1`` to view
            instead of building one (then the other env arguments must be left out).
    """

    metadata = {
        "name": "formation_v0",
        "render_modes": ["rgb_array"],
        "render_fps": 2,
        "is_parallelizable": True,
    }

    def __init__(
        self,
        formation="paper-3",
        *,
        obstacles=None,
        seed: int | None = 0,
        config=None,
        render_mode: str | None = None,
        device: torch.device | str = "cpu",
        env: FormationEnv | None = None,
        **overrides,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(
                f"render_mode must be None or one of {self.metadata['render_modes']}, "
                f"got {render_mode!r}"
            )
        if env is None:
            env = FormationEnv(
                formation,
                num_envs=1,
                obstacles=obstacles,
                seed=seed,
                config=config,
                device=device,
                **overrides,
            )
        elif env.num_envs != 1:
            raise ValueError(f"the viewed FormationEnv must have num_envs=1, got {env.num_envs}")
        self.sim = env
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / env.config.world.dt}
        n = env.num_followers
        self.possible_agents = [f"{LEADER}_0"] + [f"{FOLLOWER}_{i}" for i in range(n)]
        self.agents: list[str] = []
        names = env.formation.names
        self.vehicle_names = dict(zip(self.possible_agents, names, strict=True))
        bounds = {LEADER: observation_bounds(env, "leader")}
        bounds[FOLLOWER] = observation_bounds(env, "followers")
        self.observation_spaces = {  # one instance per agent, as PettingZoo expects
            a: spaces.Box(*bounds[a.rsplit("_", 1)[0]], dtype=np.float32)
            for a in self.possible_agents
        }
        self.action_spaces = {
            a: spaces.Box(-1.0, 1.0, (1,) if a.startswith(LEADER) else (2,), dtype=np.float32)
            for a in self.possible_agents
        }
        lo, hi = state_bounds(env)
        self.state_space = spaces.Box(lo, hi, dtype=np.float32)
        self._obs_lo = {a: s.low for a, s in self.observation_spaces.items()}
        self._obs_hi = {a: s.high for a, s in self.observation_spaces.items()}
        self._td = None
        self._trail: list[np.ndarray] = []
        self._closed = False

    # ------------------------------------------------------------------ spaces
    def observation_space(self, agent: str) -> spaces.Box:
        return self.observation_spaces[agent]

    def action_space(self, agent: str) -> spaces.Box:
        return self.action_spaces[agent]

    # ------------------------------------------------------------------ API
    def reset(self, seed: int | None = None, options: Mapping | None = None):
        """Starts an episode. ``seed`` seeds the inner env's generator; ``options`` is unused."""
        if seed is not None:
            self.sim.set_seed(int(seed))
        td = self.sim.reset()
        self._td = td
        self.agents = list(self.possible_agents)
        self._trail = [self.sim.position[0].cpu().numpy().copy()]
        return self._observations(td), self._infos(td)

    def step(self, actions: Mapping[str, np.ndarray]):
        """One step of every vehicle; ``actions`` must hold every live agent."""
        if self._td is None or not self.agents:
            raise RuntimeError("the episode is over (or never started): call reset() first")
        missing = [a for a in self.agents if a not in actions]
        unknown = [a for a in actions if a not in self.possible_agents]
        if missing or unknown:
            raise KeyError(
                f"actions must hold exactly the live agents {self.agents}; "
                f"missing {missing}, unknown {unknown}"
            )
        td = self._td
        td.set(("leader", "action"), self._action("leader_0", actions, 1).view(1, 1, 1))
        followers = [self._action(a, actions, 2) for a in self.possible_agents[1:]]
        td.set(("followers", "action"), torch.stack(followers).view(1, -1, 2))
        nxt = self.sim.step(td).get("next")
        self._td = nxt
        self._trail.append(self.sim.position[0].cpu().numpy().copy())
        obs = self._observations(nxt)
        rewards, terminations, truncations = {}, {}, {}
        for group, agents in self._groups():
            r = nxt[group, "reward"][0, :, 0].tolist()
            term = nxt[group, "terminated"][0, :, 0].tolist()
            trunc = nxt[group, "truncated"][0, :, 0].tolist()
            for i, a in enumerate(agents):
                rewards[a] = float(r[i])
                terminations[a] = bool(term[i])
                truncations[a] = bool(trunc[i])
        infos = self._infos(nxt)
        if bool(nxt["done"].any()):
            self.agents = []
        return obs, rewards, terminations, truncations, infos

    def render(self):
        """An ``[H, W, 3]`` uint8 frame of the current state (``render_mode="rgb_array"``)."""
        if self.render_mode is None:
            gymnasium.logger.warn(
                "render() called without a render_mode; use render_mode='rgb_array'"
            )
            return None
        # matplotlib is heavy to import: only when rendering
        from formation.evaluation.render import render_env

        step = 0 if self._td is None else int(self._td["step_count"][0, 0])
        trail = np.stack(self._trail) if self._trail else None
        return render_env(
            self.sim, 0, trail=trail, title=f"t = {step * self.sim.config.world.dt:.1f} s"
        )

    def state(self) -> np.ndarray:
        """The global state: :func:`formation.views.state_vector` (every vehicle's pose)."""
        return state_vector(self.sim, 0)

    def close(self) -> None:
        self._closed = True

    # ------------------------------------------------------------------ helpers
    def _groups(self):
        return (("leader", self.possible_agents[:1]), ("followers", self.possible_agents[1:]))

    def _action(self, agent: str, actions: Mapping, width: int) -> torch.Tensor:
        a = np.asarray(actions[agent], dtype=np.float32)
        if a.size != width:
            raise ValueError(
                f"action of {agent} must have {width} value(s) "
                f"({'omega' if width == 1 else 'omega, a'}), got shape {a.shape}"
            )
        return torch.as_tensor(a.reshape(width).copy(), device=self.sim.device)

    def _observations(self, td: TensorDict) -> dict[str, np.ndarray]:
        out = {}
        for group, agents in self._groups():
            values = td[group, "observation"][0].detach().cpu().numpy()
            for i, a in enumerate(agents):
                # A no-op by construction (the bounds hold); a guard against float rounding.
                out[a] = np.clip(values[i], self._obs_lo[a], self._obs_hi[a]).astype(
                    np.float32, copy=True
                )
        return out

    def _infos(self, td: TensorDict) -> dict[str, dict]:
        root = int(td["event"][0, 0])
        infos = {}
        for group, agents in self._groups():
            g = td[group]
            event = g["event"][0, :, 0].tolist()
            pos = g["position"][0].detach().cpu().numpy()
            heading = g["heading"][0, :, 0].tolist()
            speed = g["speed"][0, :, 0].tolist()
            terms = {k: v[0, :, 0].tolist() for k, v in g["reward_terms"].items()}
            slot_error = g["slot_error"][0, :, 0].tolist() if group == "followers" else None
            for i, a in enumerate(agents):
                info = {
                    "event": int(event[i]),
                    "episode_event": root,
                    "position": pos[i].astype(np.float32, copy=True),
                    "heading": float(heading[i]),
                    "speed": float(speed[i]),
                }
                if slot_error is not None:
                    info["slot_error"] = float(slot_error[i])
                for k, v in terms.items():
                    info[f"reward_{k}"] = float(v[i])  # 0 at reset
                infos[a] = info
        return infos

    def __repr__(self) -> str:
        return f"FormationParallelEnv({self.sim.num_vehicles} vehicles)"


def parallel_env(formation="paper-3", **kwargs) -> FormationParallelEnv:
    """PettingZoo-style constructor: ``parallel_env("paper-9", render_mode="rgb_array")``."""
    return FormationParallelEnv(formation, **kwargs)
