import numpy as np
import pytest
import torch
from PIL import Image

from formation import Event, FormationEnv
from formation.evaluation.render import (
    animate,
    frame_count,
    plot_trajectories,
    render_env,
    render_frame,
)
from formation.evaluation.rollout import active_discs, record_episode
from formation.sim.layouts import INACTIVE

torch.set_num_threads(1)


@pytest.fixture(scope="module")
def episode():
    return record_episode("classical", {"formation": "paper-9", "max_steps": 40}, layout=2)


def test_record_episode_shapes(episode):
    t1 = episode["positions"].shape[0]
    assert 2 <= t1 <= 41
    assert episode["positions"].shape == (t1, 9, 2)
    assert episode["headings"].shape == episode["speeds"].shape == (t1, 9)
    assert episode["slots"].shape == (t1, 8, 2)
    assert episode["slot_errors"].shape == (t1, 8)
    assert episode["events"].shape == (t1,) and episode["vehicle_events"].shape == (t1, 9)
    assert episode["events"][0] == Event.NONE and episode["event"] == episode["events"][-1]
    assert episode["event"] != Event.NONE  # the 40-step limit ends it at the latest
    assert (episode["events"][:-1] == Event.NONE).all()  # it stops at the first end
    np.testing.assert_allclose(episode["time"], 0.5 * np.arange(t1))
    np.testing.assert_allclose(episode["target"], [210.0, 210.0])
    obstacles = episode["obstacles"]
    assert obstacles.ndim == 2 and obstacles.shape[1] == 3 and len(obstacles) >= 1
    assert ((obstacles[:, 2] >= 8) & (obstacles[:, 2] <= 20)).all()  # no inactive padding
    assert episode["levels"].tolist() == [0, 1, 1, 1, 1, 2, 2, 2, 2]
    assert episode["parent_index"].tolist() == [0, 0, 0, 0, 3, 3, 4, 4]
    np.testing.assert_allclose(episode["positions"][0, 0], [-200.0, -200.0])
    err = np.linalg.norm(episode["slots"] - episode["positions"][:, 1:], axis=-1)
    np.testing.assert_allclose(err, episode["slot_errors"], atol=1e-4)


def test_record_episode_stops_at_max_steps():
    still = {"formation": "paper-3", "obstacles": []}
    ep = record_episode("classical", still, max_steps=7)
    assert ep["positions"].shape == (8, 3, 2) and ep["event"] == Event.NONE
    assert ep["layout"] is None and len(ep["obstacles"]) == 0


def test_plot_trajectories_png(episode, tmp_path):
    path = plot_trajectories(episode, tmp_path / "sub" / "traj.png")
    assert path.stat().st_size > 30_000
    with Image.open(path) as im:
        assert im.format == "PNG" and im.size == (768, 768)
        rgb = np.asarray(im.convert("RGB"))
    assert len(np.unique(rgb.reshape(-1, 3), axis=0)) > 50  # not a blank canvas


@pytest.mark.parametrize("stride", [2, 3])
def test_animate_gif_frames(episode, tmp_path, stride):
    path = animate(episode, tmp_path / "ep.gif", fps=10, stride=stride)
    states = episode["positions"].shape[0]
    with Image.open(path) as im:
        assert im.format == "GIF" and im.size == (400, 400)
        assert im.n_frames == frame_count(states, stride)
        assert im.info["duration"] == 100
    assert path.stat().st_size > 10_000
    assert frame_count(11, 2) == 6 and frame_count(12, 2) == 7 and frame_count(1, 5) == 1


def _synthetic_episode(steps: int = 400) -> dict:
    """Nine vehicles sweeping the map for ``steps`` steps, no env needed."""
    t = np.arange(steps + 1) * 0.5
    lead = np.stack((-200 + 400 * t / t[-1], -200 + 150 * np.sin(t / 15)), -1)
    offsets = np.array(
        [[0, 0], [-14, -14], [14, -14], [-28, -28], [28, -28], [-42, -42], [-14, -42],
         [14, -42], [42, -42]], dtype=np.float32,
    )  # fmt: skip
    positions = (lead[:, None] + offsets[None] + np.sin(t)[:, None, None]).astype(np.float32)
    return {
        "positions": positions,
        "headings": np.full((steps + 1, 9), 0.8, dtype=np.float32),
        "slots": positions[:, 1:] + 1.0,
        "events": np.zeros(steps + 1, dtype=np.int64),
        "event": 0,
        "time": t,
        "obstacles": np.array([[0, 0, 20], [100, -50, 12], [-80, 120, 15]], dtype=np.float32),
        "target": np.array([210.0, 210.0], dtype=np.float32),
        "target_radius": 10.0,
        "map_half_size": 250.0,
        "parent_index": np.array([0, 0, 0, 0, 3, 3, 4, 4]),
        "levels": np.array([0, 1, 1, 1, 1, 2, 2, 2, 2]),
    }


def test_gif_of_400_steps_stays_small(tmp_path):
    ep = _synthetic_episode(400)
    path = animate(ep, tmp_path / "long.gif")
    with Image.open(path) as im:
        assert im.n_frames == 201
    assert 50_000 < path.stat().st_size < 5_000_000
    png = plot_trajectories(ep, tmp_path / "long.png")
    assert png.stat().st_size > 30_000


def test_render_frame_shape_and_batching():
    env = FormationEnv("paper-9", num_envs=3, obstacles="bank")
    env.reset()
    frame = render_frame(env.position, env.heading, env.obstacles, env.target)
    assert frame.shape == (480, 480, 3) and frame.dtype == np.uint8
    single = render_frame(env.position[0], env.heading[0], env.obstacles[0], env.target)
    np.testing.assert_array_equal(frame, single)  # a batch renders env 0
    other = render_frame(env.position[1], env.heading[1], env.obstacles[1], env.target)
    assert (other != single).any()  # another layout looks different
    small = render_frame(
        env.position[0].numpy(), env.heading[0, :, None].numpy(), env.obstacles[0], [210, 210],
        size=(320, 240), title="t = 0 s",
    )  # fmt: skip
    assert small.shape == (240, 320, 3) and small.dtype == np.uint8
    view = render_env(env, index=0)
    assert view.shape == (480, 480, 3) and view.dtype == np.uint8
    assert (view != 255).any(axis=-1).mean() > 0.05  # axes, obstacles, vehicles drawn


def test_record_episode_runs_a_checkpoint_in_its_own_physics(tiny_checkpoint, recipe_sensing):
    """Without a config, a checkpoint's stored one (its observation layout, its episode limit),
    training randomisation off."""
    config = recipe_sensing.replace(world={"max_steps": 12}, randomization={"start_jitter": 0.5})
    ep = record_episode(str(tiny_checkpoint(env_config=config)), {"formation": "paper-5"})
    assert ep["positions"].shape[1] == 5 and ep["positions"].shape[0] <= 13
    np.testing.assert_allclose(ep["positions"][0, 0], [-200.0, -200.0])
    start = record_episode("classical", {"formation": "paper-5", "max_steps": 1})["positions"][0]
    np.testing.assert_array_equal(ep["positions"][0], start)  # no start jitter drawn


def test_active_discs_drop_the_padding():
    pad = [INACTIVE, INACTIVE, 0.0]
    discs = active_discs(torch.tensor([[[0.0, 0.0, 5.0], pad, [10.0, -20.0, 8.0]]]))
    np.testing.assert_array_equal(discs, [[0.0, 0.0, 5.0], [10.0, -20.0, 8.0]])
    assert active_discs(np.zeros((0, 3))).shape == (0, 3)
