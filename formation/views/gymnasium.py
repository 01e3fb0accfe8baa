"""Single-agent Gymnasium views of :class:`~formation.sim.env.FormationEnv`, and their vector form.

Importing this module registers (once)::

    formation/FollowerTracking-v0   one learning follower holds its slot behind a leader (and
                                    beside any other followers) driven by the classical
                                    controller. Default formation: a leader and one "Left"
                                    follower at 20 m. obs = that follower's observation (29,),
                                    action = (omega, a) in [-1, 1]^2.
    formation/LeaderNavigation-v0   the leader's navigation task: obs = the leader's observation
                                    (19,), action = (omega,) in [-1, 1]. A formation needs at
                                    least one follower, so the default is paper-3 with both
                                    followers driven by the classical controller (they follow
                                    the learning leader; a follower's collision truncates the
                                    leader's episode: docs/task.md,
                                    *Episode end: terminated and truncated*).

Usage::

    import gymnasium as gym
    import formation.views.gymnasium  # noqa: F401  (registers the ids)

    env = gym.make("formation/FollowerTracking-v0", formation="paper-9", follower=7)
    obs, info = env.reset(seed=0)
    obs, reward, terminated, truncated, info = env.step(env.action_space.sample())

    envs = gym.make_vec("formation/LeaderNavigation-v0", num_envs=64)  # one batched simulator

Both views hold a :class:`~formation.sim.env.FormationEnv` (``view.sim``) and a
:class:`~formation.control.classical.ClassicalController` for the scripted vehicles; the learner's
entry of the controller's action is replaced by the given action before the env steps.
``reward``, ``terminated`` and ``truncated`` are the learning vehicle's own (its group's
``reward`` / ``terminated`` / ``truncated`` entry): a follower is terminated only by its own
collision, and truncated when the episode ends for another reason (docs/task.md, *Episode
end: terminated and truncated*).

Seeding: ``reset(seed=s)`` calls ``super().reset(seed=s)`` and seeds the simulator's own torch
generator with ``view.torch_seed = self.np_random.integers(2**31)`` (the global RNG is never
touched); ``reset()`` without a seed continues from the generator's state (new layouts).

Vector form (:class:`FormationVectorEnv`, the ids' ``vector_entry_point``): ``num_envs``
formations in one FormationEnv (``batch_size=[num_envs]``), one controller call and one env step
per ``step`` for all of them. **Autoreset: next-step** (gymnasium 1.x's default,
``metadata["autoreset_mode"] = AutoresetMode.NEXT_STEP``): the step that ends a sub-env returns
its final observation with ``terminated``/``truncated``; on the next ``step`` that sub-env's
action is ignored, it is reset (a partial reset of the batched env) and the call returns its
first observation with reward 0 and both flags False.
"""

from __future__ import annotations

import gymnasium
import numpy as np
import torch
from gymnasium import spaces
from gymnasium.vector import AutoresetMode, VectorEnv
from gymnasium.vector.utils import batch_space
from tensordict import TensorDict

from formation.control.classical import ClassicalController
from formation.sim.env import FormationEnv
from formation.tree import LEFT, Follower, Formation
from formation.views import observation_bounds

__all__ = [
    "FOLLOWER_TRACKING_ID",
    "LEADER_NAVIGATION_ID",
    "FormationGymEnv",
    "FollowerTrackingEnv",
    "LeaderNavigationEnv",
    "FormationVectorEnv",
    "FollowerTrackingVectorEnv",
    "LeaderNavigationVectorEnv",
    "pair_formation",
    "register_envs",
]

FOLLOWER_TRACKING_ID = "formation/FollowerTracking-v0"
LEADER_NAVIGATION_ID = "formation/LeaderNavigation-v0"
_TASKS = ("follower", "leader")
_SEED_HIGH = 2**31


def pair_formation(distance: float = 20.0, bearing: float = LEFT) -> Formation:
    """A leader and a single follower (default: the paper's "Left" slot at 20 m)."""
    return Formation([Follower("f1", "leader", float(distance), float(bearing))])


class _Task:
    """What the learner controls in a FormationEnv, and how to read its outcome."""

    def __init__(
        self, task: str, formation, follower: int, num_envs: int, controller_kwargs, **env_kwargs
    ) -> None:
        if task not in _TASKS:
            raise ValueError(f"task must be one of {_TASKS}, got {task!r}")
        if formation is None:
            formation = pair_formation() if task == "follower" else "paper-3"
        self.sim = FormationEnv(formation, num_envs=num_envs, **env_kwargs)
        n_f = self.sim.num_followers
        if task == "follower" and not 0 <= int(follower) < n_f:
            raise ValueError(
                f"follower must be in [0, {n_f - 1}] for a formation with {n_f} followers, "
                f"got {follower!r}"
            )
        self.task = task
        self.group = "followers" if task == "follower" else "leader"
        self.index = int(follower) if task == "follower" else 0
        self.width = 2 if task == "follower" else 1
        self.controller = ClassicalController(self.sim, **dict(controller_kwargs or {}))
        lo, hi = observation_bounds(self.sim, self.group)
        self.observation_space = spaces.Box(lo, hi, dtype=np.float32)
        self.action_space = spaces.Box(-1.0, 1.0, (self.width,), dtype=np.float32)
        self.obs_lo, self.obs_hi = lo, hi

    def act(self, td: TensorDict, action: torch.Tensor) -> TensorDict:
        """The controller's actions for every vehicle, the learner's replaced by ``action``
        ``(B, width)``."""
        td = self.controller(td)
        key = (self.group, "action")
        full = td.get(key).clone()
        full[:, self.index] = action.to(full)
        td.set(key, full)
        return td

    def observation(self, td: TensorDict) -> np.ndarray:
        """``(B, obs)`` float32, a fresh array."""
        obs = td[self.group, "observation"][:, self.index].detach().cpu().numpy()
        return np.clip(obs, self.obs_lo, self.obs_hi).astype(np.float32, copy=True)

    def outcome(self, td: TensorDict) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        g, i = self.group, self.index
        return (
            td[g, "reward"][:, i, 0].detach().cpu().numpy().astype(np.float64),
            td[g, "terminated"][:, i, 0].detach().cpu().numpy().copy(),
            td[g, "truncated"][:, i, 0].detach().cpu().numpy().copy(),
        )

    def info_arrays(self, td: TensorDict) -> dict[str, np.ndarray]:
        """Per-env numbers of the learner: ``(B,)`` or ``(B, 2)`` fresh arrays."""
        g, i = self.group, self.index
        out = {
            "event": td[g, "event"][:, i, 0].cpu().numpy().astype(np.int64),
            "episode_event": td["event"][:, 0].cpu().numpy().astype(np.int64),
            "position": td[g, "position"][:, i].cpu().numpy().astype(np.float32),
            "heading": td[g, "heading"][:, i, 0].cpu().numpy().astype(np.float64),
            "speed": td[g, "speed"][:, i, 0].cpu().numpy().astype(np.float64),
        }
        if g == "followers":
            out["slot_error"] = td[g, "slot_error"][:, i, 0].cpu().numpy().astype(np.float64)
        for k, v in td[g, "reward_terms"].items():
            out[f"reward_{k}"] = v[:, i, 0].cpu().numpy().astype(np.float64)
        return out


def _render(sim: FormationEnv, index: int, trail: list[np.ndarray] | None) -> np.ndarray:
    # matplotlib is heavy to import: only when rendering
    from formation.evaluation.render import render_env

    step = int(sim.step_count[index])
    history = None if not trail else np.stack(trail)
    return render_env(sim, index, trail=history, title=f"t = {step * sim.config.world.dt:.1f} s")


class FormationGymEnv(gymnasium.Env):
    """One vehicle of one formation as a Gymnasium env (see the module docstring).

    Args:
        task: ``"follower"`` (the learner is follower ``follower``) or ``"leader"``.
        formation: a :class:`~formation.tree.Formation`, preset or file; default: a leader and
            one follower for ``"follower"``, ``"paper-3"`` for ``"leader"``.
        follower: index (in the ``followers`` group) of the learning follower.
        obstacles, config, device: passed to :class:`~formation.sim.env.FormationEnv`.
        **overrides: :class:`~formation.config.EnvConfig` fields (or ``bank_offset``), passed
            on too.
        controller_kwargs: passed to :class:`~formation.control.classical.ClassicalController`.
        render_mode: ``None`` or ``"rgb_array"``.
    """

    metadata = {"render_modes": ["rgb_array"], "render_fps": 2}

    def __init__(
        self,
        task: str = "follower",
        formation=None,
        follower: int = 0,
        *,
        obstacles=None,
        config=None,
        device: torch.device | str = "cpu",
        controller_kwargs=None,
        render_mode: str | None = None,
        **overrides,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self._task = _Task(
            task,
            formation,
            follower,
            1,
            controller_kwargs,
            obstacles=obstacles,
            config=config,
            device=device,
            **overrides,
        )
        self.sim = self._task.sim
        self.observation_space = self._task.observation_space
        self.action_space = self._task.action_space
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.sim.config.world.dt}
        self.torch_seed: int | None = None
        self._td: TensorDict | None = None
        self._done = True
        self._trail: list[np.ndarray] = []

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Starts an episode; ``options`` is unused."""
        super().reset(seed=seed)
        if seed is not None or self.torch_seed is None:
            self.torch_seed = int(self.np_random.integers(_SEED_HIGH))
            self.sim.set_seed(self.torch_seed)
        with torch.no_grad():
            self._td = self.sim.reset()
        self._done = False
        self._trail = [self.sim.position[0].cpu().numpy().copy()]
        return self._task.observation(self._td)[0], self._info(self._td)

    def step(self, action):
        if self._td is None or self._done:
            raise RuntimeError("the episode is over (or never started): call reset() first")
        a = np.asarray(action, dtype=np.float32)
        if a.size != self._task.width:
            raise ValueError(f"action must have shape {self.action_space.shape}, got {a.shape}")
        a = torch.as_tensor(a.reshape(1, -1).copy(), device=self.sim.device)
        with torch.no_grad():
            nxt = self.sim.step(self._task.act(self._td, a)).get("next")
        self._td = nxt
        self._trail.append(self.sim.position[0].cpu().numpy().copy())
        reward, term, trunc = self._task.outcome(nxt)
        self._done = bool(nxt["done"].any())
        return (
            self._task.observation(nxt)[0],
            float(reward[0]),
            bool(term[0]),
            bool(trunc[0]),
            self._info(nxt),
        )

    def _info(self, td: TensorDict) -> dict:
        info = {}
        for k, v in self._task.info_arrays(td).items():
            v = v[0]
            info[k] = v.copy() if v.ndim else v.item()
        return info

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; use 'rgb_array'")
            return None
        return _render(self.sim, 0, self._trail)

    def close(self) -> None:
        self._td = None


class FollowerTrackingEnv(FormationGymEnv):
    """``formation/FollowerTracking-v0``: the learner is follower ``follower`` (default: the only
    follower of :func:`pair_formation`), every other vehicle is scripted."""

    def __init__(self, formation=None, follower: int = 0, **kwargs) -> None:
        super().__init__("follower", formation, follower, **kwargs)


class LeaderNavigationEnv(FormationGymEnv):
    """``formation/LeaderNavigation-v0``: the learner is the leader (default formation:
    paper-3), the followers are scripted."""

    def __init__(self, formation=None, **kwargs) -> None:
        super().__init__("leader", formation, 0, **kwargs)


class FormationVectorEnv(VectorEnv):
    """``num_envs`` copies of a :class:`FormationGymEnv` task in one batched FormationEnv.

    Same arguments as :class:`FormationGymEnv`, plus ``num_envs``. Observations ``(num_envs,
    obs)`` float32, actions ``(num_envs, width)``, rewards / terminations / truncations
    ``(num_envs,)``; infos are a dict of ``(num_envs, ...)`` arrays, each with its ``_key`` mask
    (all True). Autoreset is next-step (module docstring). ``render()`` returns one frame per
    sub-env (a tuple), like gymnasium's ``SyncVectorEnv``.
    """

    metadata = {
        "render_modes": ["rgb_array"],
        "render_fps": 2,
        "autoreset_mode": AutoresetMode.NEXT_STEP,
    }

    def __init__(
        self,
        num_envs: int = 1,
        task: str = "follower",
        formation=None,
        follower: int = 0,
        *,
        obstacles=None,
        config=None,
        device: torch.device | str = "cpu",
        controller_kwargs=None,
        render_mode: str | None = None,
        **overrides,
    ) -> None:
        if render_mode is not None and render_mode not in self.metadata["render_modes"]:
            raise ValueError(f"render_mode must be None or 'rgb_array', got {render_mode!r}")
        self._task = _Task(
            task,
            formation,
            follower,
            int(num_envs),
            controller_kwargs,
            obstacles=obstacles,
            config=config,
            device=device,
            **overrides,
        )
        self.sim = self._task.sim
        self.num_envs = self.sim.num_envs
        self.single_observation_space = self._task.observation_space
        self.single_action_space = self._task.action_space
        self.observation_space = batch_space(self.single_observation_space, self.num_envs)
        self.action_space = batch_space(self.single_action_space, self.num_envs)
        self.render_mode = render_mode
        self.metadata = {**self.metadata, "render_fps": 1.0 / self.sim.config.world.dt}
        self.torch_seed: int | None = None
        self._td: TensorDict | None = None
        self._autoreset = np.zeros(self.num_envs, dtype=bool)

    def reset(self, *, seed: int | None = None, options: dict | None = None):
        """Resets every sub-env. ``seed`` (an int; a list is not supported: the sub-envs share
        one generator) seeds the simulator; ``options`` is unused."""
        if seed is not None and not isinstance(seed, int | np.integer):
            raise TypeError(
                "FormationVectorEnv.reset takes one int seed (the sub-envs share one "
                f"generator), got {seed!r}"
            )
        super().reset(seed=seed)
        if seed is not None or self.torch_seed is None:
            self.torch_seed = int(self.np_random.integers(_SEED_HIGH))
            self.sim.set_seed(self.torch_seed)
        with torch.no_grad():
            self._td = self.sim.reset()
        self._autoreset[:] = False
        return self._task.observation(self._td), self._infos(self._td)

    def step(self, actions):
        if self._td is None:
            raise RuntimeError("call reset() before step()")
        b, w = self.num_envs, self._task.width
        a = np.asarray(actions, dtype=np.float32)
        if a.size != b * w:
            raise ValueError(f"actions must have shape {(b, w)}, got {a.shape}")
        a = torch.as_tensor(a.reshape(b, w).copy(), device=self.sim.device)
        with torch.no_grad():
            current = self.sim.step(self._task.act(self._td, a)).get("next")
            reward, term, trunc = self._task.outcome(current)
            if self._autoreset.any():
                # Next-step autoreset: the sub-envs that ended at the previous step start again.
                # The reset is done on the step's TensorDict, so that the rows of the other
                # sub-envs keep their data (a reset TensorDict holding only "_reset" would come
                # back with those rows zero-padded).
                mask = torch.as_tensor(self._autoreset, device=self.sim.device).view(b, 1)
                current.set("_reset", mask)
                current = self.sim.reset(current)
                reward[self._autoreset] = 0.0
                term[self._autoreset] = False
                trunc[self._autoreset] = False
        obs = self._task.observation(current)
        infos = self._infos(current)  # the restarted sub-envs: event 0, reward terms 0
        self._td = current
        self._autoreset = term | trunc
        return obs, reward, term, trunc, infos

    def _infos(self, td: TensorDict) -> dict[str, np.ndarray]:
        infos = {}
        for k, v in self._task.info_arrays(td).items():
            infos[k] = v
            infos[f"_{k}"] = np.ones(self.num_envs, dtype=bool)
        return infos

    def render(self):
        if self.render_mode is None:
            gymnasium.logger.warn("render() called without a render_mode; use 'rgb_array'")
            return None
        return tuple(_render(self.sim, i, None) for i in range(self.num_envs))

    def close_extras(self, **kwargs) -> None:
        self._td = None


class FollowerTrackingVectorEnv(FormationVectorEnv):
    """Vector form of ``formation/FollowerTracking-v0``."""

    def __init__(self, num_envs: int = 1, formation=None, follower: int = 0, **kwargs) -> None:
        super().__init__(num_envs, "follower", formation, follower, **kwargs)


class LeaderNavigationVectorEnv(FormationVectorEnv):
    """Vector form of ``formation/LeaderNavigation-v0``."""

    def __init__(self, num_envs: int = 1, formation=None, **kwargs) -> None:
        super().__init__(num_envs, "leader", formation, 0, **kwargs)


def register_envs() -> None:
    """Registers the two ids with gymnasium (idempotent; done on import of this module)."""
    for env_id, name in (
        (FOLLOWER_TRACKING_ID, "FollowerTracking"),
        (LEADER_NAVIGATION_ID, "LeaderNavigation"),
    ):
        if env_id in gymnasium.registry:
            continue
        gymnasium.register(
            id=env_id,
            entry_point=f"{__name__}:{name}Env",
            vector_entry_point=f"{__name__}:{name}VectorEnv",
        )


register_envs()
