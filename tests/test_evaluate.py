import json
import math
import re
import runpy
import sys
from pathlib import Path

import pytest
import torch

import formation
from formation import EnvConfig, Formation, FormationEnv
from formation.checkpoint import CheckpointError
from formation.control.classical import ClassicalController
from formation.evaluation import END_KINDS, evaluate, resolve_policy, to_markdown
from formation.evaluation.cli import main, parse_env_overrides
from formation.models import load_checkpoint

torch.set_num_threads(1)

SHRINK_ERROR = 1 - 1 / math.sqrt(2)  # slot error / d of a follower at its start offset


def steps(n: int) -> EnvConfig:
    """The task's config with an episode limit of ``n`` steps."""
    return EnvConfig().replace(world={"max_steps": n})


class ConstantPolicy:
    """A deterministic stand-in policy: the same action for every vehicle at every step."""

    def __init__(self, leader: float = 0.0, followers: tuple[float, float] = (0.0, 0.0)):
        self.leader, self.followers = float(leader), torch.tensor(followers)

    def __call__(self, td):
        b, n = td.batch_size[0], td["followers", "position"].shape[-2]
        td.set(("leader", "action"), torch.full((b, 1, 1), self.leader))
        td.set(("followers", "action"), self.followers.expand(b, n, 2).clone())
        return td


def check_consistent(r: dict) -> None:
    """Invariants every result must satisfy."""
    json.dumps(r, allow_nan=False)  # JSON-serialisable, no NaN
    assert r["finished_rate"] == 1.0
    assert set(r["end_rates"]) == set(END_KINDS)
    assert sum(r["end_rates"].values()) == pytest.approx(1.0)
    assert r["success_rate"] == pytest.approx(r["end_rates"]["goal"])
    for g in ("leader", "followers"):
        assert r["returns"][g] == pytest.approx(sum(r["reward_terms"][g].values()), abs=1e-3)
    overall = r["formation_error"]["overall"]
    for k in ("mean_m", "max_m", "mean_rel", "max_rel", "worst_m", "worst_rel"):
        assert overall[k] is not None and overall[k] >= 0
    assert overall["mean_m"] <= overall["max_m"] + 1e-6 <= overall["worst_m"] + 2e-6
    if "episodes" in r:
        ep = r["episodes"]
        assert len(ep["event"]) == r["num_layouts"]
        assert sum(ep["success"]) / r["num_layouts"] == pytest.approx(r["success_rate"])
        for kind, rate in r["end_rates"].items():
            assert ep["event"].count(kind) / r["num_layouts"] == pytest.approx(rate)


def test_straight_run_gives_the_exact_constant_error():
    # Every vehicle drives straight at 10 m/s: each follower keeps its start offset, whose slot
    # error is exactly (1 - 1/sqrt(2)) d at every step, at every level.
    r = evaluate(
        ConstantPolicy(),
        "paper-9",
        config=steps(60),
        num_layouts=4,
        return_episodes=True,
    )
    check_consistent(r)
    assert r["formation"] == "paper-9" and r["num_vehicles"] == 9 and r["num_layouts"] == 4
    assert r["levels"] == [1, 1, 1, 1, 2, 2, 2, 2]
    fe = r["formation_error"]
    assert set(fe["levels"]) == {"1", "2"}
    assert set(fe["followers"]) == {"f1", "f2", "l1", "l2", "f3", "f4", "f5", "f6"}
    for stats in (fe["overall"], *fe["levels"].values(), *fe["followers"].values()):
        for k in ("mean_rel", "max_rel", "worst_rel"):
            assert stats[k] == pytest.approx(SHRINK_ERROR, abs=1e-3)
        if fe["settled_episodes"]:
            assert stats["settled_rel"] == pytest.approx(SHRINK_ERROR, abs=1e-3)
    assert fe["followers"]["l1"]["mean_m"] == pytest.approx(40 * SHRINK_ERROR, abs=0.01)
    assert fe["followers"]["f3"]["mean_m"] == pytest.approx(20 * SHRINK_ERROR, abs=0.01)
    assert r["success_rate"] == 0.0  # 60 steps cannot reach the target
    assert r["time_to_target_s"] is None and r["path_ratio"] is None
    ep = r["episodes"]
    for length, path, event in zip(
        ep["length_steps"], ep["path_length_m"], ep["event"], strict=True
    ):
        assert path == pytest.approx(5.0 * length, rel=1e-4)  # 10 m/s x 0.5 s, straight
        assert (length == 60) == (event == "time_limit")
    mean_length = sum(ep["length_steps"]) / 4
    assert r["episode_length_s"] == pytest.approx(0.5 * mean_length)
    assert r["reward_terms"]["followers"]["formation"] == pytest.approx(
        -SHRINK_ERROR * mean_length, rel=1e-3
    )
    assert r["reward_terms"]["followers"]["heading"] == pytest.approx(0.0, abs=1e-6)


def test_followers_that_ignore_a_turning_leader_get_growing_errors():
    r = evaluate(ConstantPolicy(leader=-0.5), "paper-5", config=steps(60), num_layouts=4)
    check_consistent(r)
    overall = r["formation_error"]["overall"]
    assert overall["settled_rel"] > overall["mean_rel"] > SHRINK_ERROR + 0.05
    assert overall["max_rel"] > 1.0  # the leader circles away from followers driving north
    levels = r["formation_error"]["levels"]
    assert set(levels) == {"1"} and levels["1"]["mean_m"] == pytest.approx(overall["mean_m"])


class SpiralFirstEnv(ConstantPolicy):
    """Env 0's followers spiral left at full throttle, the other envs drive straight."""

    def __call__(self, td):
        td = super().__call__(td)
        td["followers", "action"][0] = 1.0
        return td


def test_only_the_first_episode_counts():
    # Env 0: f3 (-230, -230) spirals out of the map within a few steps; envs 1-2 drive straight
    # for the 60 steps. The finished env 0 keeps being stepped meanwhile; none of those steps may
    # count (its vehicle out of the map would collect -100 per step, its path would grow).
    r = evaluate(
        SpiralFirstEnv(), "paper-9", config=steps(60), num_layouts=3,
        bank_offset=0, return_episodes=True,
    )  # fmt: skip
    check_consistent(r)
    ep = r["episodes"]
    assert ep["length_steps"][0] < 20 and ep["event"][0] in ("out_of_map", "vehicle")
    assert r["end_rates"]["goal"] == 0
    spiral_len = ep["length_steps"][0]
    assert ep["duration_s"][0] == pytest.approx(0.5 * spiral_len)
    assert ep["path_length_m"][0] == pytest.approx(5.0 * spiral_len, rel=1e-4)
    # one follower collision of -100 in env 0, at most one per vehicle elsewhere
    collision = r["reward_terms"]["followers"]["collision"]
    assert -100.0 <= collision < 0.0
    # env 0's own error statistics come from its few steps only, before the spiral grows wide
    assert max(ep["slot_error_max_m"][0]) < 60.0


def test_classical_controller_metrics():
    # Checks the metrics, not the controller's tuning: success-only statistics must agree with
    # the per-episode records, whatever the success rate.
    r = evaluate(
        "classical", "paper-9", config=steps(150), num_layouts=3,
        return_episodes=True,
    )  # fmt: skip
    check_consistent(r)
    assert r["policy"] == "classical"
    ep = r["episodes"]
    won = [i for i, s in enumerate(ep["success"]) if s]
    if won:
        assert r["time_to_target_s"] == pytest.approx(
            sum(ep["duration_s"][i] for i in won) / len(won)
        )
        assert 50.0 < r["time_to_target_s"] < 75.0  # a straight run takes about 58 s
        assert r["path_ratio"] == pytest.approx(sum(ep["path_ratio"][i] for i in won) / len(won))
        assert 0.95 < r["path_ratio"] < 1.3
        assert all(ep["return_leader"][i] > 100 for i in won)  # goal reward plus progress
    else:
        assert r["time_to_target_s"] is None and r["path_ratio"] is None
    levels = r["formation_error"]["levels"]
    assert set(levels) == {"1", "2"}
    assert (
        levels["1"]["mean_rel"] < SHRINK_ERROR
    )  # it closes the start gap, unlike driving straight


def test_bank_offset_and_layout_labels():
    r = evaluate(
        ConstantPolicy(),
        "paper-3",
        config=steps(5),
        num_layouts=3,
        bank_offset=98,
        return_episodes=True,
    )
    assert r["episodes"]["layout"] == [98, 99, 0]
    assert "episodes" not in evaluate(
        ConstantPolicy(), "paper-3", config={"world": {"max_steps": 5}}, num_layouts=2
    )


def test_resolve_policy(tmp_path):
    env = FormationEnv("paper-3", num_envs=2, obstacles="bank")
    assert isinstance(resolve_policy("classical", env), ClassicalController)
    stand_in = ConstantPolicy()
    assert resolve_policy(stand_in, env) is stand_in
    with pytest.raises(CheckpointError, match="missing.pt: no such file"):
        resolve_policy(tmp_path / "missing.pt", env)
    with pytest.raises(TypeError, match="a policy must be"):
        resolve_policy(3, env)
    with pytest.raises(ValueError, match="unknown policy"):
        resolve_policy("clasical", env)


def test_checkpoint_of_another_format_is_refused(tiny_checkpoint):
    old = tiny_checkpoint("old.pt", fmt="formation-ddpg/1")
    with pytest.raises(ValueError, match="checkpoint format 'formation-ddpg/1'.*retrain"):
        evaluate(str(old), "paper-3", num_layouts=1)


def test_checkpoint_policy_runs_on_a_larger_formation(tiny_checkpoint):
    ckpt = tiny_checkpoint()
    r = evaluate(str(ckpt), "paper-5", config=steps(20), num_layouts=2)
    check_consistent(r)
    assert r["policy"] == "tiny" and r["num_vehicles"] == 5


def test_to_markdown_table():
    cfg = steps(30)
    results = [
        evaluate(ConstantPolicy(), "paper-9", config=cfg, num_layouts=2, policy_name="straight"),
        evaluate(ConstantPolicy(), "paper-3", config=cfg, num_layouts=2, policy_name="straight"),
    ]
    table = to_markdown(results)
    lines = table.strip().splitlines()
    assert len(lines) == 4
    widths = {line.count("|") for line in lines}
    assert len(widths) == 1  # every row has the header's columns
    for word in ("success", "obstacle", "route", "vehicle", "out of map", "time limit"):
        assert word in lines[0]
    assert lines[2].startswith("| straight | paper-9 (9) | 2 |")
    assert "L1 29.3 %, L2 29.3 %" in lines[2] or "L1 –, L2 –" in lines[2]
    assert "29.3 %" in lines[3]


def test_cli_end_to_end(tmp_path, monkeypatch, capsys):
    """``python -m formation.evaluate`` (its file run as ``__main__``, as ``-m`` does, in this
    process): the JSON, the table on stdout and in a file, and the pictures."""
    out, md, pictures = tmp_path / "r.json", tmp_path / "r.md", tmp_path / "pics"
    argv = [
        "formation.evaluate", "--policy", "classical", "--formation", "paper-3",
        "--num-layouts", "2", "--out", str(out), "--markdown", str(md), "--render",
        str(pictures), "--layout", "1", "--max-steps", "40",
    ]  # fmt: skip
    monkeypatch.setattr(sys, "argv", argv)
    with pytest.raises(SystemExit) as done:
        runpy.run_path(str(Path(formation.__file__).parent / "evaluate.py"), run_name="__main__")
    assert done.value.code == 0
    results = json.loads(out.read_text())
    assert len(results) == 1
    assert results[0]["formation"] == "paper-3" and results[0]["num_layouts"] == 2
    assert results[0]["max_steps"] == 40
    check_consistent(results[0])
    table = md.read_text()
    assert "| classical | paper-3 (3) | 2 |" in table
    assert table in capsys.readouterr().out
    png, gif = (
        pictures / "classical_paper-3_layout1.png",
        pictures / "classical_paper-3_layout1.gif",
    )
    assert png.stat().st_size > 20_000 and gif.stat().st_size > 10_000


def test_cli_errors(tmp_path, capsys):
    with pytest.raises(SystemExit) as err:
        main(["--checkpoint", str(tmp_path / "nope.pt"), "--formation", "paper-3"])
    assert err.value.code == 2
    assert "nope.pt: no such file" in capsys.readouterr().err
    with pytest.raises(SystemExit) as err:
        main(["--policy", "classical", "--formation", "paper-4"])
    assert err.value.code == 2
    assert "unknown formation preset 'paper-4'" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["--formation", "paper-3"])  # neither --policy nor --checkpoint
    capsys.readouterr()


def test_cli_formation_file_and_json_list(tmp_path, capsys):
    path = tmp_path / "vee.json"
    path.write_text(json.dumps(Formation.preset("paper-5").to_dict()))
    out = tmp_path / "r.json"
    code = main(
        ["--policy", "classical", "--formation", str(path), "paper-3", "--num-layouts", "1",
         "--max-steps", "10", "--out", str(out)]
    )  # fmt: skip
    assert code == 0
    results = json.loads(out.read_text())
    assert [r["formation"] for r in results] == ["vee", "paper-3"]
    assert results[0]["num_vehicles"] == 5
    assert "| classical | vee (5) |" in capsys.readouterr().out


def test_leader_policy_drives_only_the_leader():
    cfg = steps(120)
    alone = evaluate("classical", "paper-3", config=cfg, num_layouts=2, layouts=[])
    same = evaluate(
        "classical", "paper-3", config=cfg, num_layouts=2, layouts=[], leader_policy="classical"
    )
    assert same["policy"] == "classical (leader: classical)"
    assert same["formation_error"] == alone["formation_error"]
    assert same["success_rate"] == alone["success_rate"] == 1.0
    # a leader that never turns misses the north-east target; the classical followers still
    # follow it (their slot errors stay small), while constant followers alone drift away
    straight, short = ConstantPolicy(leader=0.0), dict(config=steps(60))
    kw = dict(num_layouts=2, layouts=[], settle_time=15.0, **short)
    behind = evaluate("classical", "paper-3", leader_policy=straight, **kw)
    assert behind["success_rate"] == 0.0
    assert behind["policy"] == "classical (leader: ConstantPolicy)"
    drifting = evaluate(straight, "paper-3", **kw)
    settled = behind["formation_error"]["overall"]["settled_rel"]
    assert settled < 0.05 < drifting["formation_error"]["overall"]["settled_rel"]


def test_cli_leader_policy(tmp_path, capsys):
    out = tmp_path / "r.json"
    args = ["--policy", "classical", "--formation", "paper-3", "--num-layouts", "2"]
    assert (
        main([*args, "--max-steps", "40", "--leader-policy", "classical", "--out", str(out)]) == 0
    )
    assert json.loads(out.read_text())[0]["policy"] == "classical (leader: classical)"
    with pytest.raises(SystemExit):
        main([*args, "--leader-policy", "classical", "--render", str(tmp_path)])
    assert "--leader-policy" in capsys.readouterr().err


def test_a_loaded_checkpoint_is_evaluated_in_its_own_physics(tiny_checkpoint):
    path = tiny_checkpoint(env_config=steps(20).replace(leader_turn_speed_fraction=1.0))
    by_path = evaluate(str(path), "paper-5", num_layouts=2)
    loaded = evaluate(load_checkpoint(path), "paper-5", num_layouts=2, policy_name="tiny")
    assert by_path["max_steps"] == loaded["max_steps"] == 20
    assert loaded == by_path


def test_cli_shield(tmp_path, capsys):
    out = tmp_path / "r.json"
    args = ["--policy", "classical", "--formation", "paper-3", "--num-layouts", "2"]
    assert main([*args, "--max-steps", "40", "--shield", "--out", str(out)]) == 0
    assert json.loads(out.read_text())[0]["policy"] == "classical + shield"
    with pytest.raises(SystemExit):
        main([*args, "--shield", "--shield-margin", "-1"])
    assert "--shield: margin must be a finite number >= 0" in capsys.readouterr().err
    assert main([*args, "--max-steps", "10", "--shield", "--render", str(tmp_path)]) == 0
    assert (tmp_path / "classical_shield_paper-3_layout0.gif").is_file()
    with pytest.raises(SystemExit):
        main([*args, "--shield-margin", "2"])
    assert "--shield-margin without --shield" in capsys.readouterr().err


def test_parse_env_overrides_reads_yaml_values_and_names_bad_items():
    parsed = parse_env_overrides(
        ["obstacles.min_obstacles=0", "sensing.slot_error_scale=2.5", "world.target=[0, 90]"]
    )
    assert parsed == {
        "obstacles.min_obstacles": 0,
        "sensing.slot_error_scale": 2.5,
        "world.target": [0, 90],
    }
    assert parse_env_overrides(["world={max_steps: 30, dt: 0.25}"]) == {
        "world": {"max_steps": 30, "dt": 0.25}
    }
    for items, message in [
        (["obstacles.min_obstacles"], "'obstacles.min_obstacles' is not GROUP.KEY=VALUE"),
        (["=3"], "'=3' is not GROUP.KEY=VALUE"),
        (["min_obstacles=0"], "give the key with its group, obstacles.min_obstacles=0"),
        (["speed=3"], "'speed' is no EnvConfig key; give GROUP.KEY=VALUE, groups: world,"),
        (["world.dt=0.5", "world.dt=0.25"], "'world.dt' is given twice"),
        (["world.target=[0, 90"], "the value is not YAML"),
    ]:
        with pytest.raises(ValueError, match=re.escape(message)):
            parse_env_overrides(items)


def test_cli_env_overrides(tmp_path, capsys):
    out = tmp_path / "r.json"
    args = ["--policy", "classical", "--formation", "paper-3", "--num-layouts", "2"]
    empty = ["--env", "obstacles.min_obstacles=0", "--env", "obstacles.max_obstacles=0"]
    assert main([*args, *empty, "--env", "world.max_steps=30", "--out", str(out)]) == 0
    result = json.loads(out.read_text())[0]
    assert result["max_steps"] == 30
    # the same episodes as the API on layouts without discs
    same = evaluate("classical", "paper-3", config=steps(30), num_layouts=2, layouts=[])
    assert result["formation_error"] == same["formation_error"]
    capsys.readouterr()
    for flag, message in [
        ("obstacles.min_obstacle=0", "unknown EnvConfig key obstacles.min_obstacle"),
        ("world.min_obstacles=0", "unknown EnvConfig key world.min_obstacles"),
        ("sensing.leader_sees_half_width=maybe", "leader_sees_half_width must be true or false"),
        ("follower_sees_walls=true", "'follower_sees_walls' (= True) was removed"),
        ("world.max_steps", "--env: 'world.max_steps' is not GROUP.KEY=VALUE"),
        ("max_steps=30", "give the key with its group, world.max_steps=30"),
    ]:
        with pytest.raises(SystemExit) as err:
            main([*args, "--env", flag])
        assert err.value.code == 2
        assert message in capsys.readouterr().err
    for both in (["--env", "world.max_steps=30"], ["--env", "world={max_steps: 30}"]):
        with pytest.raises(SystemExit):
            main([*args, "--max-steps", "20", *both])
        assert "--max-steps and --env world.max_steps=... both given" in capsys.readouterr().err
