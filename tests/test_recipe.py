"""Smoke tests of recipes/ddpg_formation.py, run as a user would, with tiny settings."""

import json
import os
import subprocess
import sys
from pathlib import Path

import pytest
import torch

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "ddpg_formation.py"

TINY = [
    "env.num_envs=4",
    "+env.overrides.max_steps=25",
    "collector.frames_per_batch=40",
    "collector.init_random_frames=40",
    "buffer.batch_size=32",
    "optim.updates_per_batch=2",
    "network.num_cells=16",
    "eval.num_layouts=2",
    "eval.num_layouts_during_training=2",
    "eval.formations=[paper-3]",
    "logger.progress_bar=false",
    "threads=1",
]

# a run that trains a few updates and writes a checkpoint, nothing else
SHORT = [
    *TINY,
    "collector.total_frames=120",
    "eval.interval_frames=0",
    "eval.formations=[]",
    "eval.render=false",
    "checkpoint.interval_frames=0",
    "logger.backend=none",
]


def run(*overrides: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
    env = dict(os.environ, HYDRA_FULL_ERROR="0", PYTHONHASHSEED="0")
    proc = subprocess.run(
        [sys.executable, str(RECIPE), *overrides],
        cwd=ROOT,
        capture_output=True,
        text=True,
        env=env,
        timeout=timeout,
    )
    if check and proc.returncode != 0:
        raise AssertionError(f"recipe failed:\n{proc.stdout[-3000:]}\n{proc.stderr[-3000:]}")
    return proc


def test_smoke_train_checkpoint_resume_and_evaluate(tmp_path):
    out = tmp_path / "run"
    run(
        *TINY,
        f"output_dir={out}",
        "collector.total_frames=160",
        "eval.interval_frames=80",
        "checkpoint.interval_frames=80",
        "eval.render=true",
        "eval.formations=[paper-3,paper-5]",
        "eval.selection_formations=[recipes/formations/train-7.yaml]",
        "eval.keep_validated=true",
        "eval.average_fraction=1.0",
        "eval.snapshot_interval_frames=null",  # a snapshot at each validation
        "loss.preactivation_weight.leader=0.01",
        "loss.preactivation_weight.followers=0",  # the path without the penalty
    )
    for name in (
        "checkpoint.pt",
        "report.md",
        "results.json",
        "learning_curves.png",
        "success_curve.png",
        "paper-3_trajectory.png",
        "paper-3.gif",
        "timing.json",
        "best.pt",
    ):
        assert (out / name).is_file(), name
    assert list((out / "logs").rglob("*.csv")), "csv logger wrote nothing"
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["counters"]["frames"] == 160
    assert len(ckpt["evals"]) == 2
    assert set(ckpt["evals"][0]["selection_success"]) == {
        "paper-3",
        "recipes/formations/train-7.yaml",
    }
    assert set(ckpt["evals"][0]["selection_settled_error"]) == set(
        ckpt["evals"][0]["selection_success"]
    )
    # eval.keep_validated: one loadable policy per validation, named by its frame count
    assert sorted(p.name for p in (out / "validated").iterdir()) == ["160.pt", "80.pt"]
    kept = torch.load(out / "validated" / "80.pt", weights_only=True)
    assert kept["counters"]["frames"] == 80
    # eval.average_fraction=1.0: a checkpoint deploys the mean of the weights of every
    # validation so far, and keeps those snapshots for a resume
    last = torch.load(out / "validated" / "160.pt", weights_only=True)
    assert [s["frames"] for s in kept["snapshots"]] == [80]
    assert [s["frames"] for s in last["snapshots"]] == [80, 160]
    for k, v in last["actors"]["followers"].items():
        first, second = (s["actors"]["followers"][k] for s in last["snapshots"])
        torch.testing.assert_close(v, (first + second) / 2)
        torch.testing.assert_close(first, kept["actors"]["followers"][k])
    best = [s["frames"] for s in torch.load(out / "best.pt", weights_only=True)["snapshots"]]
    assert (
        f"({best[0]} to {best[-1]} frames; `eval.average_fraction`"
        in (out / "report.md").read_text()
    )
    live = last["losses"]["followers"]
    assert any(
        not torch.equal(v, live[f"actor_network_params.{k}"])
        for k, v in last["actors"]["followers"].items()
    )
    results = json.loads((out / "results.json").read_text())
    # shield.report_rows: each policy alone and behind the safety shield, per formation
    assert [(r["policy"], r["formation"]) for r in results] == [
        (policy, name)
        for name in ("paper-3", "paper-5")
        for policy in ("ddpg", "ddpg + shield", "classical", "classical + shield")
    ]
    assert "Rows `+ shield`" in (out / "report.md").read_text()

    # resume continues from the checkpoint's counters, into a new folder
    resumed = tmp_path / "resumed"
    run(
        *TINY,
        f"output_dir={resumed}",
        "collector.total_frames=240",
        f"checkpoint.resume={out / 'checkpoint.pt'}",
        "eval.interval_frames=80",
        "eval.snapshot_interval_frames=null",
        "eval.average_fraction=0.5",
        "eval.render=false",
        "eval.compare_classical=false",
    )
    again = torch.load(resumed / "checkpoint.pt", weights_only=True)
    assert again["counters"]["frames"] == 240
    assert again["counters"]["iteration"] == ckpt["counters"]["iteration"] + 2
    assert len(again["history"]) == len(ckpt["history"]) + 2
    # its speed counts only its own updates: 2 iterations x 2 updates x 2 groups
    assert json.loads((resumed / "timing.json").read_text())["gradient_updates"] == 8
    # the snapshots travel with the run; at 240 frames, average_fraction=0.5 keeps those taken
    # at 120 frames or later: the 160-frame one of the first run and the new one
    assert [s["frames"] for s in again["snapshots"]] == [160, 240]
    for k, v in again["snapshots"][0]["actors"]["followers"].items():
        assert torch.equal(v, ckpt["snapshots"][1]["actors"]["followers"][k])
    # the resumed run changed the weights
    w0 = ckpt["actors"]["followers"]
    w1 = again["actors"]["followers"]
    assert any(not torch.equal(w0[k], w1[k]) for k in w0)

    # the checkpoint drives paper-9 zero-shot through the evaluation CLI
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "formation.evaluate",
            "--checkpoint",
            str(out / "checkpoint.pt"),
            "--formation",
            "paper-9",
            "--num-layouts",
            "2",
            "--out",
            str(tmp_path / "p9.json"),
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert proc.returncode == 0, proc.stderr[-2000:]
    p9 = json.loads((tmp_path / "p9.json").read_text())
    p9 = p9[0] if isinstance(p9, list) else p9
    assert p9["num_vehicles"] == 9


@pytest.mark.parametrize(
    "override, message",
    [
        ("optim.actor_lrr=0.1", "Key 'actor_lrr' not in 'OptimSection'"),
        ("optim.actor_lr=fast", "could not be converted to Float"),
        ("collector.total_frames=1.5", "could not be converted to Integer"),
        ("network.activation=sigmoid", "network.activation must be one of"),
        ("+env.overrides.max_step=10", "unknown EnvConfig key(s) ['max_step']"),
        ("env.formation=paper-4", "unknown formation preset 'paper-4'"),
        ("eval.selection_formations=[paper-9]", "model selection must use other formations"),
        ("env.mix_formations=[paper-9]", "the evaluated formations stay out of training"),
        ("env.mix_share=0", "mix_share must lie in (0, 1]"),
        ("eval.average_fraction=1.5", "eval.average_fraction must lie in [0, 1]"),
        (
            "loss.preactivation_weight.followers=-0.1",
            "loss.preactivation_weight.followers must be >= 0",
        ),
        ("loss.preactivation_weight.folowers=0.1", "Key 'folowers' not in 'GroupWeights'"),
        ("loss.teacher_weight=-1", "loss.teacher_weight must be >= 0"),
        ("optim.leader_updates_per_batch=0", "optim.leader_updates_per_batch must be > 0"),
        ("optim.actor_update_interval=0", "optim.actor_update_interval must be > 0"),
        ("eval.snapshot_interval_frames=-1", "eval.snapshot_interval_frames must be >= 0"),
        ("train.time_budget_s=-5", "train.time_budget_s must be >= 0"),
        ("train.budget_includes_report=maybe", "budget_includes_report"),
        ("shield.horizon_steps=0", "shield: horizon_steps must be an integer >= 1"),
        ("shield.margin=-1", "shield: margin must be a finite number >= 0"),
        ("shield.horizon=3", "Key 'horizon' not in 'ShieldSection'"),
        ("exploration.teacher_share_init=1.5", "exploration.teacher_share_init must lie in [0, 1]"),
        (
            "exploration.teacher_share_fraction=0",
            "exploration.teacher_share_fraction must lie in (0, 1]",
        ),
    ],
)
def test_bad_config_fails_before_training(override, message, tmp_path):
    proc = run(override, f"output_dir={tmp_path / 'x'}", check=False)
    assert proc.returncode != 0
    assert message in proc.stdout + proc.stderr
    assert not (tmp_path / "x" / "checkpoint.pt").exists()


def test_same_seed_same_losses(tmp_path):
    common = SHORT
    histories = []
    for name in ("a", "b"):
        run(*common, f"output_dir={tmp_path / name}")
        ckpt = torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)
        histories.append(
            [{k: v for k, v in r.items() if k.startswith("loss/")} for r in ckpt["history"]]
        )
    assert histories[0] == histories[1]
    assert any(histories[0])  # losses were logged at all
    run(*common, f"output_dir={tmp_path / 'c'}", "seed=1")
    other = torch.load(tmp_path / "c" / "checkpoint.pt", weights_only=True)["history"]
    assert [{k: v for k, v in r.items() if k.startswith("loss/")} for r in other] != histories[0]
    # the default pre-tanh penalty (0.001 per group) is part of each group's actor loss
    run(
        *common,
        f"output_dir={tmp_path / 'd'}",
        "loss.preactivation_weight.leader=0",
        "loss.preactivation_weight.followers=0",
    )
    plain = torch.load(tmp_path / "d" / "checkpoint.pt", weights_only=True)["history"]
    for g in ("leader", "followers"):
        with_penalty = [r[f"loss/{g}/actor"] for r in histories[0] if f"loss/{g}/actor" in r]
        without = [r[f"loss/{g}/actor"] for r in plain if f"loss/{g}/actor" in r]
        assert with_penalty and with_penalty != without


def test_leader_updates_per_batch_sets_the_leaders_gradient_steps(tmp_path):
    """optim.leader_updates_per_batch=1 beside the followers' 2: 3 gradient steps per
    iteration instead of 4, and another leader training."""
    run(*SHORT, f"output_dir={tmp_path / 'one'}", "optim.leader_updates_per_batch=1")
    run(*SHORT, f"output_dir={tmp_path / 'two'}")
    steps = {
        name: json.loads((tmp_path / name / "timing.json").read_text())["gradient_updates"]
        for name in ("one", "two")
    }
    # 120 frames in 40-frame batches: 3 iterations, each with updates (the 40 random frames
    # are the first batch, which the updates follow)
    assert steps == {"one": 3 * (1 + 2), "two": 3 * (2 + 2)}
    one, two = (
        torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)["history"]
        for name in ("one", "two")
    )
    assert [r.get("loss/leader/actor") for r in one] != [r.get("loss/leader/actor") for r in two]


def test_snapshot_interval_sets_the_averaged_weights_without_changing_training(tmp_path):
    """eval.snapshot_interval_frames takes the average's snapshots without a validation; the
    training (every logged loss) is that of a run without them."""
    common = [*SHORT, "collector.total_frames=160", "eval.average_fraction=1.0"]
    run(*common, f"output_dir={tmp_path / 'snap'}", "eval.snapshot_interval_frames=40")
    run(*common, f"output_dir={tmp_path / 'none'}", "eval.snapshot_interval_frames=null")
    snap, none = (
        torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)
        for name in ("snap", "none")
    )
    assert [s["frames"] for s in snap["snapshots"]] == [40, 80, 120, 160]
    assert none["snapshots"] == []  # eval.interval_frames=0 and no snapshot interval: none
    for g in ("leader", "followers"):
        newest = snap["snapshots"][-1]["actors"][g]
        for k, v in snap["actors"][g].items():
            mean = torch.stack([s["actors"][g][k] for s in snap["snapshots"]]).mean(0)
            torch.testing.assert_close(v, mean)
        assert any(not torch.equal(v, newest[k]) for k, v in snap["actors"][g].items())
    untimed = [
        [{k: v for k, v in r.items() if k != "time_s"} for r in c["history"]] for c in (snap, none)
    ]
    assert untimed[0] == untimed[1]


def test_fused_optimiser_makes_the_same_update(tmp_path):
    """optim.fused (the default) only changes the kernels: Adam's fused step and a foreach
    gradient norm give the per-tensor run's losses to float rounding, and the checkpoint's
    optimisers say which kernel ran. (A small max_grad_norm: every step is clipped.)"""
    histories, fused = [], []
    for name, flag in (("fused", "true"), ("plain", "false")):
        run(
            *SHORT,
            f"output_dir={tmp_path / name}",
            f"optim.fused={flag}",
            "optim.max_grad_norm=0.01",
        )
        ckpt = torch.load(tmp_path / name / "checkpoint.pt", weights_only=True)
        histories.append([r for r in ckpt["history"] if "loss/followers/value" in r])
        groups = [
            group
            for opts in ckpt["optimizers"].values()
            for opt in opts.values()
            for group in opt["param_groups"]
        ]
        fused.append({group["fused"] for group in groups})
    assert fused == [{True}, {None}]
    assert histories[0]
    for a, b in zip(*histories, strict=True):
        for key in (k for k in a if k.startswith("loss/")):
            assert a[key] == pytest.approx(b[key], rel=1e-3, abs=1e-5), key


def test_teacher_weight_adds_the_classical_followers_term(tmp_path):
    """loss.teacher_weight > 0 (the default is 8): the followers' transitions carry the
    classical followers' action, their actor loss includes the term (logged as
    loss/followers/teacher), and the leader's does not."""
    out = tmp_path / "t"
    common = SHORT
    run(*common, f"output_dir={out}", "loss.teacher_weight=1.0")
    history = torch.load(out / "checkpoint.pt", weights_only=True)["history"]
    taught = [r["loss/followers/teacher"] for r in history if "loss/followers/teacher" in r]
    assert taught and all(0.0 < v < 4.0 for v in taught)  # a mean square of [-1, 1] gaps
    assert not any("loss/leader/teacher" in r for r in history)
    run(*common, f"output_dir={tmp_path / 'p'}", "loss.teacher_weight=0")
    plain = torch.load(tmp_path / "p" / "checkpoint.pt", weights_only=True)["history"]
    assert not any("loss/followers/teacher" in r for r in plain)
    actor = [r["loss/followers/actor"] for r in history if "loss/followers/actor" in r]
    assert actor != [r["loss/followers/actor"] for r in plain if "loss/followers/actor" in r]


def test_mix_formations_train_with_the_teacher(tmp_path):
    """env.mix_formations with the default teacher: the labels follow each episode's tree
    (tests/test_teacher.py), so the run trains and logs the teacher term."""
    out = tmp_path / "m"
    run(*SHORT, f"output_dir={out}", "env.mix_formations=[recipes/formations/chain-3.yaml]")
    history = torch.load(out / "checkpoint.pt", weights_only=True)["history"]
    assert any(r.get("loss/followers/teacher", 0.0) > 0.0 for r in history)


def test_teacher_share_executes_the_labels_while_it_lasts(tmp_path):
    """exploration.teacher_share_init > 0: the share is logged as it falls to 0 over its
    fraction of the iterations and checkpointed; the collected data, and so the losses,
    differ from a run without it; it needs the teacher's labels."""
    common = [*SHORT, "collector.total_frames=200", "exploration.teacher_share_fraction=0.5"]
    run(*common, f"output_dir={tmp_path / 'mix'}", "exploration.teacher_share_init=1.0")
    run(*common, f"output_dir={tmp_path / 'off'}")
    mix, off = (
        torch.load(tmp_path / name / "checkpoint.pt", weights_only=True) for name in ("mix", "off")
    )
    # 5 iterations: int(0.5 * 5) = 2 steps from 1.0 to 0, one step after each iteration
    assert [r["train/followers/teacher_share"] for r in mix["history"]] == [0.5, 0, 0, 0, 0]
    assert float(mix["teacher_share"]) == 0.0 and off["teacher_share"] is None
    assert not any("train/followers/teacher_share" in r for r in off["history"])
    losses = [[r.get("loss/followers/value") for r in c["history"]] for c in (mix, off)]
    assert losses[0] != losses[1]
    proc = run(
        *common,
        f"output_dir={tmp_path / 'x'}",
        "exploration.teacher_share_init=0.5",
        "loss.teacher_weight=0",
        check=False,
    )
    assert proc.returncode != 0
    assert "exploration.teacher_share_init > 0 needs loss.teacher_weight > 0" in proc.stderr
    proc = run(
        *common,
        f"output_dir={tmp_path / 'y'}",
        "exploration.teacher_share_init=0.5",
        f"checkpoint.resume={tmp_path / 'off' / 'checkpoint.pt'}",
        "collector.total_frames=240",
        check=False,
    )
    assert proc.returncode != 0
    assert "was trained without exploration.teacher_share_init" in proc.stderr


def test_actor_update_interval_steps_the_actors_at_every_other_critic_step(tmp_path):
    """optim.actor_update_interval=2: each group's critic takes every gradient step, its actor
    every second (Adam's step counts), and the run trains otherwise than with 1."""
    run(*SHORT, f"output_dir={tmp_path / 'two'}", "optim.actor_update_interval=2")
    run(*SHORT, f"output_dir={tmp_path / 'one'}")
    two, one = (
        torch.load(tmp_path / name / "checkpoint.pt", weights_only=True) for name in ("two", "one")
    )
    # 3 iterations of 2 gradient steps per group
    assert two["counters"]["steps"] == one["counters"]["steps"] == {"leader": 6, "followers": 6}
    for ckpt, actor_steps in ((two, 3), (one, 6)):
        for g in ("leader", "followers"):
            counts = {
                name: {float(s["step"]) for s in opt["state"].values()}
                for name, opt in ckpt["optimizers"][g].items()
            }
            assert counts == {"loss_actor": {actor_steps}, "loss_value": {6.0}}
    losses = [[r.get("loss/leader/value") for r in c["history"]] for c in (two, one)]
    assert losses[0] != losses[1]


def test_time_budget_keeps_the_classical_rows_time_for_the_report(tmp_path):
    out = tmp_path / "run"
    proc = run(
        *TINY,
        f"output_dir={out}",
        "collector.total_frames=100000",
        "train.time_budget_s=0.001",  # exhausted after the first iteration
        "eval.interval_frames=0",
        "eval.render=false",
        "logger.backend=none",
    )
    timing = json.loads((out / "timing.json").read_text())
    ckpt = torch.load(out / "checkpoint.pt", weights_only=True)
    assert ckpt["counters"]["frames"] == 40  # one iteration, then the budget stops it
    budget = timing["budget"]
    assert budget["include_report"] and budget["budget_s"] == 0.001
    assert budget["report_reserve_measured_s"] > 0  # the classical rows, timed before training
    assert timing["run_s"] >= timing["train_time_s"] + timing["report_s"]
    assert "run: " in proc.stdout
    results = json.loads((out / "results.json").read_text())
    assert [r["policy"] for r in results] == [
        "ddpg",
        "ddpg + shield",
        "classical",
        "classical + shield",
    ]
    assert "Budget: 0 s for the whole run" in (out / "report.md").read_text()


def test_time_budget_without_classical_rows_warns_that_it_keeps_no_reserve(tmp_path):
    out = tmp_path / "run"
    proc = run(
        *SHORT,
        f"output_dir={out}",
        "train.time_budget_s=600",
        "eval.compare_classical=false",
    )
    assert "train.budget_includes_report needs eval.compare_classical=true" in proc.stderr
    timing = json.loads((out / "timing.json").read_text())
    assert timing["budget"]["report_reserve_measured_s"] == 0.0
