"""The PettingZoo and Gymnasium views of FormationEnv: API checkers and agreement with the
native env (same simulator, same seed, same actions -> the same numbers)."""

import importlib.util
import warnings
from pathlib import Path

import gymnasium as gym
import numpy as np
import pytest
import torch
from gymnasium.utils.env_checker import check_env
from pettingzoo.test import api_test, parallel_api_test, parallel_seed_test
from pettingzoo.test.render_test import collect_render_results
from pettingzoo.utils import parallel_to_aec
from torchrl.envs import PettingZooWrapper, check_env_specs

import formation.views.gymnasium as fgym
from formation import Event, FormationEnv
from formation.control.classical import ClassicalController
from formation.views import observation_bounds, state_bounds
from formation.views.pettingzoo import FormationParallelEnv, parallel_env

torch.set_num_threads(1)

PRESETS = ["paper-3", "paper-9"]
ROOT = Path(__file__).resolve().parents[1]


# ---------------------------------------------------------------------------------- PettingZoo
def test_agents_and_spaces():
    env = parallel_env("paper-9")
    native = FormationEnv("paper-9")
    assert env.possible_agents == ["leader_0"] + [f"follower_{i}" for i in range(8)]
    assert env.vehicle_names["follower_2"] == "l1"
    obs_l = native.observation_spec["leader", "observation"].shape[-1]
    obs_f = native.observation_spec["followers", "observation"].shape[-1]
    for a in env.possible_agents:
        o, s = env.observation_space(a), env.action_space(a)
        leader = a == "leader_0"
        assert o.shape == ((obs_l,) if leader else (obs_f,)) and o.dtype == np.float32
        assert np.isfinite(o.low).all() and np.isfinite(o.high).all()
        assert s.shape == ((1,) if leader else (2,)) and s.dtype == np.float32
        assert (s.low == -1).all() and (s.high == 1).all()
        assert env.observation_space(a) is o and env.action_space(a) is s
    assert env.state_space.shape == (9 * 5,)


@pytest.mark.filterwarnings("ignore:Agents have different observation space sizes")
@pytest.mark.filterwarnings("ignore:Observations are different shapes")  # leader 19, followers 29
@pytest.mark.parametrize("preset", PRESETS)
def test_pettingzoo_checkers(preset):
    parallel_api_test(parallel_env(preset), num_cycles=1000)
    parallel_seed_test(lambda: parallel_env(preset))
    api_test(parallel_to_aec(parallel_env(preset)), num_cycles=1000)


def test_render():
    aec = parallel_to_aec(parallel_env("paper-3", render_mode="rgb_array"))
    frames = collect_render_results(aec)
    assert len(frames) == 5
    for f in frames:
        assert isinstance(f, np.ndarray) and f.dtype == np.uint8 and f.ndim == 3
        assert f.shape[2] == 3
    assert not np.array_equal(frames[0], frames[-1])  # the vehicles moved
    with pytest.raises(ValueError, match="render_mode"):
        parallel_env("paper-3", render_mode="human")
    quiet = parallel_env("paper-3")
    quiet.reset(seed=0)
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        assert quiet.render() is None


@pytest.mark.filterwarnings("ignore:PettingZoo in TorchRL is tested using version")
@pytest.mark.parametrize("preset", PRESETS)
def test_torchrl_pettingzoo_wrapper(preset):
    env = PettingZooWrapper(parallel_env(preset), return_state=True)
    n_f = FormationEnv(preset).num_followers
    assert env.group_map == {
        "leader": ["leader_0"],
        "follower": [f"follower_{i}" for i in range(n_f)],
    }
    check_env_specs(env, seed=0)
    td = env.rollout(5)
    assert td["next", "follower", "observation"].shape[-2:] == (n_f, 29)
    assert td["next", "leader", "info", "event"].shape[-1:] == (1,)  # one leader
    assert td["next", "follower", "info", "position"].shape[-2:] == (n_f, 2)


def _native_actions(td, rng, mode):
    b, n = td.batch_size[0], td["followers", "observation"].shape[-2]
    if mode == "random":
        lead = torch.as_tensor(rng.uniform(-1, 1, (b, 1, 1)), dtype=torch.float32)
        foll = torch.as_tensor(rng.uniform(-1, 1, (b, n, 2)), dtype=torch.float32)
        return lead, foll
    out = mode(td.clone())
    return out["leader", "action"].clone(), out["followers", "action"].clone()


@pytest.mark.parametrize(
    ("preset", "mode"), [("paper-9", "classical"), ("paper-3", "random"), ("paper-9", "random")]
)
def test_pettingzoo_view_matches_native_env(preset, mode):
    """Same seed, same actions: the same observations, rewards, positions and flags, step by
    step, over two full episodes (the second after an unseeded reset)."""
    seed = 5
    native = FormationEnv(preset, num_envs=1, seed=123)
    view = FormationParallelEnv(preset, seed=456)
    controller = ClassicalController(native) if mode == "classical" else "random"
    rng = np.random.default_rng(0)
    agents = view.possible_agents
    groups = (("leader", agents[:1]), ("followers", agents[1:]))
    ends = []
    for episode in range(2):
        if episode == 0:
            native.set_seed(seed)
        td = native.reset()
        obs, infos = view.reset(seed=seed if episode == 0 else None)
        assert torch.equal(native.obstacles, view.sim.obstacles)
        for step in range(1000):
            for group, names in groups:
                for i, a in enumerate(names):
                    np.testing.assert_array_equal(obs[a], td[group, "observation"][0, i].numpy())
                    np.testing.assert_array_equal(
                        infos[a]["position"], td[group, "position"][0, i].numpy()
                    )
                    assert infos[a]["event"] == int(td[group, "event"][0, i, 0])
            if step and not view.agents:
                break
            lead, foll = _native_actions(td, rng, controller)
            actions = {"leader_0": lead[0, 0].numpy()}
            actions.update({a: foll[0, i].numpy() for i, a in enumerate(agents[1:])})
            obs, rew, term, trunc, infos = view.step(actions)
            td.set(("leader", "action"), lead)
            td.set(("followers", "action"), foll)
            td = native.step(td).get("next")
            for group, names in groups:
                for i, a in enumerate(names):
                    assert rew[a] == float(td[group, "reward"][0, i, 0])
                    assert term[a] == bool(td[group, "terminated"][0, i, 0])
                    assert trunc[a] == bool(td[group, "truncated"][0, i, 0])
                    if group == "followers":
                        assert infos[a]["slot_error"] == float(td[group, "slot_error"][0, i, 0])
            assert (not view.agents) == bool(td["done"].any())
        else:
            raise AssertionError("episode did not end")
        ends.append(int(td["event"][0, 0]))
        # everyone's episode ended, each either terminated or truncated (docs/task.md, *Episode
        # end: terminated and truncated*)
        assert all(term[a] or trunc[a] for a in agents)
        assert not any(term[a] and trunc[a] for a in agents)
        if mode == "classical":
            assert ends[-1] == Event.GOAL and term["leader_0"] and not term["follower_0"]
    assert step > 1


def test_seeding_uses_the_env_generator_only():
    env = parallel_env("paper-3")
    global_np = np.random.get_state  # noqa: NPY002 - the legacy global RNG must stay untouched
    torch_state, np_state = torch.random.get_rng_state(), global_np()[1].copy()
    layouts = []
    for seed in (11, 11, 12):
        env.reset(seed=seed)
        layouts.append(env.sim.obstacles.clone())
    assert torch.equal(torch_state, torch.random.get_rng_state())
    assert np.array_equal(np_state, global_np()[1])
    assert torch.equal(layouts[0], layouts[1]) and not torch.equal(layouts[0], layouts[2])


def test_step_errors():
    env = parallel_env("paper-3")
    with pytest.raises(RuntimeError, match="reset"):
        env.step({})
    env.reset(seed=0)
    with pytest.raises(KeyError, match="follower_1"):
        env.step({"leader_0": [0.0], "follower_0": [0.0, 0.0]})
    with pytest.raises(ValueError, match="2 value"):
        env.step({"leader_0": [0.0], "follower_0": [0.0], "follower_1": [0.0, 0.0]})


# the recipe's observation options and its training draws (which widen the bounds)
OPTIONS = dict(
    sensing={
        "slot_error_scale": 2.0,
        "leader_sees_half_width": True,
        "leader_sees_turn_range": True,
        "leader_sees_turn_rate": True,
        "follower_sees_turn_rate": True,
    },
    vehicles={"leader_turn_speed_fraction": 1.0},
    randomization={
        "formation_scale_min": 0.6,
        "formation_scale_max": 2.5,
        "bearing_jitter": 0.3,
        "leader_width_scale_max": 3.0,
        "start_jitter": 0.5,
        "follower_only_obstacles": 8,
    },
)


@pytest.mark.parametrize(
    ("preset", "options"), [("paper-3", {}), ("paper-9", OPTIONS)], ids=["default", "recipe"]
)
def test_observation_bounds_hold_on_random_rollouts(preset, options):
    """Random actions drive followers far from their slots: the bounds are the geometric ones,
    not [-1, 1], and they hold."""
    env = FormationEnv(preset, num_envs=32, seed=3, **options)
    td = env.rollout(150, break_when_any_done=False)
    for group in ("leader", "followers"):
        lo, hi = observation_bounds(env, group)
        obs = td["next", group, "observation"].flatten(0, -2).numpy()
        assert (obs >= lo).all() and (obs <= hi).all()
    lo, hi = state_bounds(env)
    assert (lo < hi).all()


# ---------------------------------------------------------------------------------- Gymnasium
@pytest.mark.parametrize("env_id", [fgym.FOLLOWER_TRACKING_ID, fgym.LEADER_NAVIGATION_ID])
def test_gymnasium_check_env(env_id):
    assert env_id in gym.registry
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # check_env's warnings (bounds, reuse, render ...) fail
        check_env(gym.make(env_id, render_mode="rgb_array").unwrapped)
    env = gym.make(env_id)
    obs, info = env.reset(seed=0)
    assert obs.shape == env.observation_space.shape and obs.dtype == np.float32
    assert env.action_space.shape == ((2,) if "Follower" in env_id else (1,))


def _gym_native_twin(view, num_envs, obstacles=None):
    """A native env like the view's simulator, seeded like it."""
    sim = view.sim
    native = FormationEnv(
        sim.formation, num_envs, obstacles, seed=view.torch_seed, config=sim.config
    )
    return native, ClassicalController(native)


@pytest.mark.parametrize("env_id", [fgym.FOLLOWER_TRACKING_ID, fgym.LEADER_NAVIGATION_ID])
def test_gymnasium_view_matches_native_env(env_id):
    env = gym.make(env_id, formation="paper-3", **({"follower": 1} if "Follower" in env_id else {}))
    view = env.unwrapped
    obs, _ = env.reset(seed=3)
    native, controller = _gym_native_twin(view, 1)
    td = native.reset()
    group, index = view._task.group, view._task.index
    env.action_space.seed(0)
    for _ in range(400):
        np.testing.assert_array_equal(obs, td[group, "observation"][0, index].numpy())
        action = env.action_space.sample()
        obs, reward, term, trunc, info = env.step(action)
        td = controller(td)
        full = td[group, "action"].clone()
        full[0, index] = torch.as_tensor(action)
        td.set((group, "action"), full)
        td = native.step(td).get("next")
        assert reward == float(td[group, "reward"][0, index, 0])
        assert term == bool(td[group, "terminated"][0, index, 0])
        assert trunc == bool(td[group, "truncated"][0, index, 0])
        np.testing.assert_array_equal(info["position"], td[group, "position"][0, index].numpy())
        if term or trunc:
            break
    else:
        raise AssertionError("episode did not end")
    assert bool(td["done"].any())
    with pytest.raises(RuntimeError, match="reset"):
        env.step(env.action_space.sample())


@pytest.mark.parametrize("task", ["follower", "leader"])
def test_vector_env_shapes_and_native_agreement(task):
    """One batched simulator; next-step autoreset; the same numbers as a native env driven by
    the same actions (with the same partial resets)."""
    b = 6
    env_id = fgym.FOLLOWER_TRACKING_ID if task == "follower" else fgym.LEADER_NAVIGATION_ID
    # Discs 6 to 30 m ahead of the learner in sub-envs 0-3 (none in its way in 4-5), and a
    # 20-step limit: the sub-envs end at different steps, so some restart while others run.
    x, y = (-210.0, -210.0) if task == "follower" else (-200.0, -200.0)
    discs = [[x, y + 12.0 + 8.0 * i, 6.0] for i in range(4)] + [[200.0, -200.0, 6.0]] * 2
    obstacles = torch.tensor(discs).view(b, 1, 3)
    envs = gym.make_vec(env_id, num_envs=b, max_steps=20, obstacles=obstacles)
    vec = envs.unwrapped
    assert isinstance(vec, fgym.FormationVectorEnv) and vec.sim.num_envs == b
    assert vec.metadata["autoreset_mode"] == gym.vector.AutoresetMode.NEXT_STEP
    width = 2 if task == "follower" else 1
    assert envs.action_space.shape == (b, width)
    obs, infos = envs.reset(seed=4)
    assert obs.shape == (b, envs.single_observation_space.shape[0]) and obs.dtype == np.float32
    assert obs in envs.observation_space and infos["event"].shape == (b,)

    native, controller = _gym_native_twin(vec, b, obstacles)
    assert torch.equal(native.starts, vec.sim.starts)
    td = native.reset()
    group, index = vec._task.group, vec._task.index
    envs.action_space.seed(1)
    autoreset = np.zeros(b, dtype=bool)
    ended = partial = 0
    for _ in range(45):
        actions = envs.action_space.sample()
        obs, rew, term, trunc, infos = envs.step(actions)
        assert rew.shape == term.shape == trunc.shape == (b,) and rew.dtype == np.float64
        td = controller(td)
        full = td[group, "action"].clone()
        full[:, index] = torch.as_tensor(actions)
        td.set((group, "action"), full)
        nxt = native.step(td).get("next")
        stepped = nxt.clone()
        r = nxt[group, "reward"][:, index, 0].numpy().astype(np.float64)
        te = nxt[group, "terminated"][:, index, 0].numpy()
        tr = nxt[group, "truncated"][:, index, 0].numpy()
        running = ~autoreset
        if autoreset.any():
            nxt.set("_reset", torch.as_tensor(autoreset)[:, None])
            nxt = native.reset(nxt)  # partial reset: the running rows keep their data
            r[autoreset], te[autoreset], tr[autoreset] = 0.0, False, False
            start = native.starts[index + 1 if group == "followers" else 0].numpy()
            np.testing.assert_array_equal(
                infos["position"][autoreset], np.broadcast_to(start, (int(autoreset.sum()), 2))
            )
            assert (infos["event"][autoreset] == 0).all()
        # The running sub-envs: exactly the native step (compared before any reset).
        np.testing.assert_array_equal(
            obs[running], stepped[group, "observation"][running, index].numpy()
        )
        np.testing.assert_array_equal(
            infos["event"][running], stepped[group, "event"][running, index, 0].numpy()
        )
        np.testing.assert_array_equal(obs, nxt[group, "observation"][:, index].numpy())
        np.testing.assert_array_equal(rew, r)
        np.testing.assert_array_equal(term, te)
        np.testing.assert_array_equal(trunc, tr)
        assert not (autoreset & (term | trunc)).any()  # a restarted sub-env is running
        partial += int(autoreset.any() and not autoreset.all())
        td, autoreset = nxt, te | tr
        ended += int(autoreset.sum())
    assert ended >= b  # every sub-env ended at least once (the 20-step limit at the latest)
    assert partial > 0  # some steps restarted some sub-envs while the others ran on
    frames = fgym.FormationVectorEnv(2, task, render_mode="rgb_array")
    frames.reset(seed=0)
    assert [f.shape[-1] for f in frames.render()] == [3, 3]
    envs.close()


def test_vector_env_matches_gymnasium_sync_vector_env():
    """With one sub-env, the batched vector env and gymnasium's own SyncVectorEnv over the
    single-env view (next-step autoreset) give the same trajectories, resets included."""
    kwargs = {"max_steps": 10, "formation": "paper-3"}
    mine = gym.make_vec(fgym.FOLLOWER_TRACKING_ID, num_envs=1, **kwargs)
    sync = gym.make_vec(fgym.FOLLOWER_TRACKING_ID, num_envs=1, vectorization_mode="sync", **kwargs)
    assert isinstance(sync, gym.vector.SyncVectorEnv)
    for a, b in zip(mine.reset(seed=9)[:1], sync.reset(seed=9)[:1], strict=True):
        np.testing.assert_array_equal(a, b)
    mine.action_space.seed(2)
    for _ in range(25):
        action = mine.action_space.sample()
        out_m, out_s = mine.step(action), sync.step(action)
        for x, y in zip(out_m[:4], out_s[:4], strict=True):
            np.testing.assert_array_equal(x, y)


# ---------------------------------------------------------------------------------- example
@pytest.mark.parametrize("with_checkpoint", [False, True], ids=["fresh", "checkpoint"])
def test_interop_example_passes(capsys, recipe_checkpoint, with_checkpoint):
    """The example, with a fresh policy and with the checkpoint of a short run of the recipe's
    defaults on another formation than its training one (built by env_from_checkpoint)."""
    path = ROOT / "examples" / "pettingzoo_interop.py"
    spec = importlib.util.spec_from_file_location("pettingzoo_interop", path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    args = ["--formation", "paper-9", "--seed", "2"]
    if with_checkpoint:
        args += ["--checkpoint", str(recipe_checkpoint)]
    with torch.random.fork_rng():
        assert module.main(args) == 0
    assert "OK" in capsys.readouterr().out
