"""The diagnostics under benchmarks/ that the docs' tables come from."""

import importlib.util
from pathlib import Path

import pytest

from formation import FormationEnv
from formation.evaluation import evaluate, resolve_policy

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_slot_error_sources_add_up_to_the_settled_error():
    sources = _load("slot_error_sources")
    env = FormationEnv("paper-3", num_envs=1, obstacles="bank")
    parts = sources.error_sources(resolve_policy("classical", env), env)
    samples = sum(parts[s]["samples"] for s in sources.SITUATIONS)
    total = sum(parts[s]["error_sum_m"] for s in sources.SITUATIONS)
    # one episode, two followers with the same settled steps: the sample mean is the
    # evaluation's settled error, and every sample falls in exactly one situation
    result = evaluate("classical", "paper-3", num_layouts=1)
    settled = result["formation_error"]["overall"]["settled_m"]
    steps = round(result["episode_length_s"] / env.config.world.dt)
    assert samples == 2 * (steps - round(20.0 / env.config.world.dt) + 1)
    assert parts["leader"]["steps"] == samples // 2 and parts["leader"]["turn_change_sum"] >= 0
    assert total / samples == pytest.approx(settled, rel=1e-5)
    rel = result["formation_error"]["overall"]["settled_rel"]
    assert parts["floor"]["settled_rel"] == pytest.approx(rel, rel=1e-5)
    assert 0.0 <= parts["floor"]["floor_rel"] <= parts["floor"]["settled_rel"]
    assert parts["slot in an obstacle"]["samples"] + parts["near an obstacle"]["samples"] > 0


def test_slot_error_sources_in_the_open():
    sources = _load("slot_error_sources")
    env = FormationEnv("paper-3", num_envs=2, obstacles=[])
    parts = sources.error_sources(resolve_policy("classical", env), env)
    assert parts["slot in an obstacle"]["samples"] == parts["near an obstacle"]["samples"] == 0
    assert parts["open, parent steady"]["samples"] > 0


def test_slot_error_sources_cli_env_overrides(tmp_path, capsys, tiny_checkpoint):
    import json

    from formation import EnvConfig

    # the classical rows use only the checkpoint's env config
    ckpt = tiny_checkpoint(env_config=EnvConfig().replace(max_steps=45))
    sources, out = _load("slot_error_sources"), tmp_path / "s.json"
    args = ["--checkpoint", str(ckpt), "--policy", "classical", "--formations", "paper-3"]
    empty = [
        "--env",
        "obstacles.min_obstacles=0",
        "--env",
        "obstacles.max_obstacles=0",
        "--num-layouts",
        "2",
    ]
    assert sources.main([*args, *empty, "--out", str(out)]) == 0
    parts = json.loads(out.read_text())[0]["sources"]
    assert parts["slot in an obstacle"]["samples"] == parts["near an obstacle"]["samples"] == 0
    assert parts["open, parent steady"]["samples"] + parts["after a parent's turn"]["samples"] > 0
    capsys.readouterr()
    with pytest.raises(SystemExit) as err:
        sources.main([*args, "--env", "max_obstacle=0"])
    assert err.value.code == 2
    assert "'max_obstacle' is no EnvConfig key" in capsys.readouterr().err


def test_slot_error_sources_floor_counts_a_slot_inside_a_disc():
    import math

    import torch

    sources = _load("slot_error_sources")

    def straight(td):  # every vehicle keeps its heading (north) and speed
        b, n = td.batch_size[0], td["followers", "position"].shape[-2]
        td.set(("leader", "action"), torch.zeros(b, 1, 1))
        td.set(("followers", "action"), torch.zeros(b, n, 2))
        return td

    # paper-3 heading north from (-200, -200): the Left follower's slot runs up the line
    # x = -200 - 20 sin(pi/4), the follower itself (started shrunk) up x = -200 - 10; a disc of
    # 3 m centred 2.5 m outside the slot's line, 300 m ahead, takes the slot 1.5 m deep (the
    # vehicle radius included) and stays 6.6 m from the follower
    x = -200.0 - 20.0 * math.sin(math.pi / 4) - 2.5
    runs = {}
    for name, discs in (("disc", [(x, 100.0, 3.0)]), ("open", [])):
        env = FormationEnv("paper-3", num_envs=1, obstacles=discs)
        runs[name] = sources.error_sources(straight, env)["floor"]
    assert runs["open"]["floor_rel"] == 0.0
    assert 0.0 < runs["disc"]["floor_rel"] < runs["disc"]["settled_rel"]
    assert runs["disc"]["settled_rel"] == pytest.approx(runs["open"]["settled_rel"], rel=1e-6)


def test_robustness_table_env_overrides_reach_every_policy(tmp_path, monkeypatch, tiny_checkpoint):
    from formation import EnvConfig

    table = _load("robustness_table")
    ckpt = tiny_checkpoint(env_config=EnvConfig().replace(max_obstacles=12))
    seen = {}

    def rows(policies, suites, **kwargs):
        (label,) = policies
        seen[label] = kwargs.get("config")
        return []

    monkeypatch.setattr(table, "robustness_rows", rows)
    monkeypatch.setattr(table, "robustness_markdown", lambda rows: "")
    monkeypatch.setattr(table, "formation_markdown", lambda rows: "")
    args = [str(ckpt), "--suites", "bank", "--out", str(tmp_path)]
    table.main(args)  # each checkpoint in its own physics; the classical controller in the first's
    assert seen["ddpg (1 seeds)"] is None
    assert seen["classical"].obstacles.max_obstacles == 12
    table.main([*args, "--env", "obstacles.max_obstacles=8"])
    ddpg, classical = seen["ddpg (1 seeds)"], seen["classical"]
    assert ddpg.obstacles.max_obstacles == classical.obstacles.max_obstacles == 8
    assert classical == ddpg.full_leader_steering()
    with pytest.raises(TypeError, match="obstacles.max_obstacle"):
        table.main([*args, "--env", "obstacles.max_obstacle=8"])


def test_update_step_times_both_groups_one_after_the_other_and_side_by_side(capsys):
    import json

    import torch

    threads = torch.get_num_threads()
    try:
        _load("update_step").main(
            ["--rounds", "2", "--block", "1", "--steps", "3", "--threads", "1"]
            + ["env.num_envs=4", "network.num_cells=16", "buffer.batch_size=16"]
            + ["optim.updates_per_batch=2"]
        )
    finally:
        torch.set_num_threads(threads)
    result = json.loads(capsys.readouterr().out)
    iteration = result["ms_per_iteration_updates"]
    assert set(iteration) == {"one_after_the_other", "side_by_side"}
    assert all(ms > 0 for ms in iteration.values())
    assert result["updates_per_group_and_iteration"] == 2 and result["num_cells"] == 16
