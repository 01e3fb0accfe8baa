"""recipes/ddpg_formation.py with tiny settings: once as a user runs it (a subprocess: train,
validate, checkpoint, report, resume, the evaluation CLI), and in this process for the rest
(Hydra's ``main(cfg)`` on a composed config), each run shared by the tests that read it."""

import json
import os
import subprocess
import sys
import threading
import warnings

import pytest
import torch
from recipe_runs import RECIPE, ROOT, SHORT, TINY, config, recipe, run_here, untimed

from formation.config import EnvConfig
from formation.training.teacher import TEACHER_KEY


def run(*overrides: str, check: bool = True, timeout: float = 300) -> subprocess.CompletedProcess:
    """The recipe as a user runs it, in a subprocess."""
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


def losses(history: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if k.startswith("loss/")} for row in history]


# ----------------------------------------------------------------------------- as a user runs it
@pytest.fixture(scope="module")
def full_run(tmp_path_factory):
    """160 frames with two validations (one selection formation), two checkpoints, snapshots
    at each 40 frames all averaged, the report on paper-3 and paper-5 with renders."""
    out = tmp_path_factory.mktemp("full") / "run"
    run(
        *TINY,
        f"output_dir={out}",
        "collector.total_frames=160",
        "eval.interval_frames=80",
        "checkpoint.interval_frames=80",
        "eval.render=true",
        "eval.formations=[paper-3,paper-5]",
        "eval.selection_formations=[recipes/formations/train-7.yaml]",
        "eval.average_fraction=1.0",
        "eval.suites=[delay]",
    )
    return out


@pytest.fixture(scope="module")
def resumed_run(full_run, tmp_path_factory):
    """``full_run`` continued to 240 frames in a new folder, averaging the last half."""
    out = tmp_path_factory.mktemp("resumed") / "run"
    run(
        *TINY,
        f"output_dir={out}",
        "collector.total_frames=240",
        f"checkpoint.resume={full_run / 'checkpoint.pt'}",
        "eval.interval_frames=80",
        "eval.average_fraction=0.5",
        "eval.render=false",
        "eval.compare_classical=false",
    )
    return out


def test_a_run_writes_its_report(full_run):
    for name in (
        "config.yaml",
        "checkpoint.pt",
        "best.pt",
        "report.md",
        "results.json",
        "history.json",
        "evals.json",
        "learning_curves.png",
        "success_curve.png",
        "paper-3_trajectory.png",
        "paper-3.gif",
        "timing.json",
    ):
        assert (full_run / name).is_file(), name
    assert list((full_run / "logs").rglob("*.csv")), "csv logger wrote nothing"
    results = json.loads((full_run / "results.json").read_text())
    # shield.report_rows: each policy alone and behind the safety shield, per formation
    assert [(r["policy"], r["formation"]) for r in results] == [
        (policy, name)
        for name in ("paper-3", "paper-5")
        for policy in ("ddpg", "ddpg + shield", "classical", "classical + shield")
    ]
    report = (full_run / "report.md").read_text()
    assert "Rows `+ shield`" in report
    # eval.suites: the suites of both policies; the shield refuses the actuation delay
    assert "## Robustness suites" in report and "| delay | paper-3 1-step delay |" in report
    robust = json.loads((full_run / "robustness.json").read_text())
    assert [(r["policy"], r["summary"]["formations"]) for r in robust] == [
        ("ddpg", 4),
        ("ddpg + shield", 0),
        ("classical", 4),
        ("classical + shield", 0),
    ]
    assert "(40 to 160 frames; `eval.average_fraction`" in report


def test_validations_and_snapshots(full_run):
    ckpt = torch.load(full_run / "checkpoint.pt", weights_only=True)
    assert ckpt["counters"]["frames"] == 160
    assert [e["frames"] for e in ckpt["evals"]] == [80, 160]
    for key in ("selection_success", "selection_settled_error"):
        assert set(ckpt["evals"][0][key]) == {"paper-3", "recipes/formations/train-7.yaml"}
    best = torch.load(full_run / "best.pt", weights_only=True)
    best_score = max(e["score"] for e in ckpt["evals"])
    assert best["evals"][-1]["score"] == best_score
    # eval.average_fraction=1.0: the checkpoint deploys the mean of every snapshot's weights
    assert [s["frames"] for s in ckpt["snapshots"]] == [40, 80, 120, 160]
    for g in ("leader", "followers"):
        for k, v in ckpt["actors"][g].items():
            mean = torch.stack([s["actors"][g][k] for s in ckpt["snapshots"]]).mean(0)
            torch.testing.assert_close(v, mean)
        live = ckpt["losses"][g]
        assert any(
            not torch.equal(v, live[f"actor_network_params.{k}"])
            for k, v in ckpt["actors"][g].items()
        )


def test_the_checkpoint_stores_the_grouped_env_config(full_run):
    ckpt = torch.load(full_run / "checkpoint.pt", weights_only=True)
    stored = ckpt["env_config"]
    assert set(stored) == {
        "world",
        "obstacles",
        "vehicles",
        "sensing",
        "rewards",
        "randomization",
        "disturbances",
    }
    cfg = EnvConfig.from_dict(stored)
    assert cfg.world.max_steps == 25  # +env.config.world.max_steps
    assert cfg.sensing.slot_error_scale == 2.0  # the YAML's
    assert cfg.randomization.formation_scale_min == 0.6
    assert ckpt["config"]["env"]["config"]["world"] == {"max_steps": 25}


def test_resume_continues_the_run(full_run, resumed_run):
    ckpt = torch.load(full_run / "checkpoint.pt", weights_only=True)
    again = torch.load(resumed_run / "checkpoint.pt", weights_only=True)
    assert again["counters"]["frames"] == 240
    assert again["counters"]["iteration"] == ckpt["counters"]["iteration"] + 2
    assert again["history"][: len(ckpt["history"])] == ckpt["history"]
    assert len(again["history"]) == len(ckpt["history"]) + 2
    assert [e["frames"] for e in again["evals"]] == [80, 160, 240]
    # its speed counts only its own updates: 2 iterations x 2 updates x 2 groups
    assert json.loads((resumed_run / "timing.json").read_text())["gradient_updates"] == 8
    # the snapshots travel with the run; at 240 frames, average_fraction=0.5 keeps those taken
    # at 120 frames or later
    assert [s["frames"] for s in again["snapshots"]] == [120, 160, 200, 240]
    for k, v in again["snapshots"][0]["actors"]["followers"].items():
        assert torch.equal(v, ckpt["snapshots"][2]["actors"]["followers"][k])
    w0, w1 = ckpt["losses"]["followers"], again["losses"]["followers"]
    assert any(not torch.equal(w0[k], w1[k]) for k in w0 if "actor_network_params" in k)


def test_the_checkpoint_drives_paper_9_through_the_evaluation_cli(full_run, tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            "-m",
            "formation.evaluate",
            "--checkpoint",
            str(full_run / "checkpoint.pt"),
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


def test_a_bad_config_fails_before_training(tmp_path):
    proc = run("+env.config.sensing.slot_eror_scale=1", f"output_dir={tmp_path / 'x'}", check=False)
    assert proc.returncode != 0
    assert "unknown EnvConfig key sensing.slot_eror_scale" in proc.stderr
    assert not (tmp_path / "x" / "checkpoint.pt").exists()


# ----------------------------------------------------------------------------- the config
def _messages(err: BaseException) -> str:
    parts = []
    while err is not None:
        parts.append(str(err))
        err = err.__cause__ or err.__context__
    return "\n".join(parts)


@pytest.mark.parametrize(
    "override, message",
    [
        ("optim.actor_lrr=0.1", "Key 'actor_lrr' not in 'OptimSection'"),
        ("optim.actor_lr=fast", "could not be converted to Float"),
        ("collector.total_frames=1.5", "could not be converted to Integer"),
        ("network.activation=sigmoid", "network.activation must be one of"),
        ("+env.config.world.max_step=10", "unknown EnvConfig key world.max_step"),
        ("+env.config.wrld.max_steps=10", "unknown EnvConfig key 'wrld'; groups: world"),
        ("env.config.sensing.slot_error_scale=-1", "slot_error_scale must be >= 0"),
        ("env.formation=paper-4", "unknown formation preset 'paper-4'"),
        ("eval.selection_formations=[paper-9]", "model selection must use other formations"),
        ("eval.average_fraction=1.5", "eval.average_fraction must lie in [0, 1]"),
        ("eval.snapshot_interval_frames=0", "eval.snapshot_interval_frames must be > 0"),
        (
            "loss.preactivation_weight.followers=-0.1",
            "loss.preactivation_weight.followers must be >= 0",
        ),
        ("loss.preactivation_weight.folowers=0.1", "Key 'folowers' not in 'GroupWeights'"),
        ("loss.teacher_weight=-1", "loss.teacher_weight must be >= 0"),
        ("loss.gamma=0", "loss.gamma and loss.tau must lie in (0, 1]"),
        ("train.time_budget_s=-5", "train.time_budget_s must be >= 0"),
        ("shield.horizon_steps=0", "shield: horizon_steps must be an integer >= 1"),
        ("shield.margin=-1", "shield: margin must be a finite number >= 0"),
        ("shield.horizon=3", "Key 'horizon' not in 'ShieldSection'"),
        ("optim.fused=false", "Key 'fused' not in 'OptimSection'"),  # a deleted option
        ("env.mix_formations=[]", "Key 'mix_formations' not in 'EnvSection'"),
        ("collector.workers=0", "collector.workers must be > 0"),
        ("collector.workers=3", "env.num_envs (64) must be a multiple of collector.workers (3)"),
        ("collector.backend=mpi", "collector.backend must be one of"),
        ("collector.ray.adress=auto", "Key 'adress' not in 'RaySection'"),
        ("collector.ray.num_cpus=-1", "collector.ray.num_cpus, num_gpus and memory_mb"),
        ("eval.suites=[dens]", "eval.suites: unknown suite 'dens'; suites: bank, dense"),
    ],
)
def test_a_bad_config_is_named(override, message):
    with pytest.raises(Exception) as info:  # noqa: PT011 - Hydra's, TypeError or ValueError
        recipe.check_config(config(override))
    assert message in _messages(info.value)


def test_suites_in_the_report_need_a_run_without_a_time_budget():
    with pytest.raises(ValueError, match="the budget keeps time for the bank's rows only"):
        recipe.check_config(config("eval.suites=[dense]", "train.time_budget_s=600"))
    recipe.check_config(config("eval.suites=[dense, failures]"))


def test_sync_workers_split_the_frames_per_batch():
    with pytest.raises(ValueError, match=r"frames_per_batch \(645\) must be a multiple"):
        recipe.check_config(config("collector.workers=2", "collector.frames_per_batch=645"))
    recipe.check_config(  # async: each iteration is one worker's 645 frames
        config("collector.workers=2", "collector.frames_per_batch=645", "collector.sync=false")
    )


def test_the_recipe_builds_what_its_config_says():
    """The loss weights, the teacher's labels and the step counts reach the learners."""
    torch.manual_seed(0)
    env, learners, _ = recipe.build(config(*SHORT))
    assert TEACHER_KEY in env.observation_spec.keys(True)  # ClassicalFollowerLabels
    assert env.base_env.config.world.max_steps == 25
    assert learners["leader"].loss.preactivation_weight == 0.001
    assert learners["followers"].loss.teacher_weight == 8.0
    assert learners["leader"].loss.teacher_key is None
    assert learners["followers"].teacher and not learners["leader"].teacher
    assert learners["followers"].updates_per_batch == 2
    for learner in learners.values():
        for opt in learner.optimizers.values():
            assert opt.param_groups[0]["fused"]
    plain_env, plain, _ = recipe.build(config(*SHORT, "loss.teacher_weight=0"))
    assert TEACHER_KEY not in plain_env.observation_spec.keys(True)
    assert plain["followers"].loss.teacher_key is None and not plain["followers"].teacher


# ----------------------------------------------------------------------------- short runs
@pytest.fixture(scope="module")
def short_runs(tmp_path_factory):
    """In this process: SHORT twice, with another seed, with no pre-tanh penalty, without
    the weight average (average_fraction=0), and on two threads (the groups side by side)."""
    root = tmp_path_factory.mktemp("short")
    one_thread = [o for o in SHORT if o != "threads=1"]
    variants = {
        "a": [],
        "again": [],
        "seed": ["seed=1"],
        "plain": ["loss.preactivation_weight.leader=0", "loss.preactivation_weight.followers=0"],
        "current": ["eval.average_fraction=0"],
    }
    runs = {name: run_here(root / name, *SHORT, *extra) for name, extra in variants.items()}
    runs["two threads"] = run_here(root / "two", *one_thread, "threads=2")
    return runs


def test_the_same_seed_trains_the_same(short_runs):
    a, again, other = short_runs["a"], short_runs["again"], short_runs["seed"]
    assert untimed(a["history"]) == untimed(again["history"])
    for g in ("leader", "followers"):
        for k, v in a["losses"][g].items():
            assert torch.equal(v, again["losses"][g][k]), k
    assert any(losses(a["history"]))  # losses were logged at all
    assert losses(other["history"]) != losses(a["history"])


def test_two_threads_train_the_groups_side_by_side_to_the_same_run(short_runs):
    """threads=2 runs the leader's and the followers' gradient steps in two threads
    (formation.training.learner.update_groups); every weight and logged value is that of the
    one-thread run, bit for bit."""
    a, two = short_runs["a"], short_runs["two threads"]
    assert untimed(a["history"]) == untimed(two["history"])
    for part in ("losses", "actors"):
        for g in ("leader", "followers"):
            assert a[part][g].keys() == two[part][g].keys()
            for k, v in a[part][g].items():
                assert torch.equal(v, two[part][g][k]), (part, g, k)


def test_update_groups_on_threads_learns_as_one_after_the_other():
    """update_groups on the recipe's pool (group_threads): each group's steps run on a pool
    thread, the weights and scalars are those of the groups one after the other, and the
    exploration type (which each loss sets and restores) is as before."""
    from torchrl.envs.utils import exploration_type

    from formation.models import GROUPS
    from formation.training.learner import group_threads, update_groups

    def built():
        torch.manual_seed(0)
        env, learners, explore = recipe.build(config(*SHORT))
        with torch.no_grad():
            batch = env.rollout(10, explore, break_when_any_done=False)
        return learners, batch

    (one, batch), (two, _) = built(), built()
    update_groups(one, batch, learn=False)
    update_groups(two, batch, learn=False)
    threads = {}
    for g in GROUPS:
        learn = two[g].learn

        def record(samples, g=g, learn=learn):
            threads[g] = threading.current_thread().name
            return learn(samples)

        two[g].learn = record
    before = exploration_type()
    torch.manual_seed(1)
    rows_one = update_groups(one, batch)
    threads_before = torch.get_num_threads()
    with group_threads() as pool:
        torch.manual_seed(1)
        rows_two = update_groups(two, batch, pool=pool)
    assert exploration_type() == before
    assert torch.get_num_threads() == threads_before  # the pool's setting stays in its threads
    assert all(n.startswith("group-learner") for n in threads.values()) and len(threads) == 2
    assert rows_one == rows_two and any(k.startswith("loss/leader") for k in rows_one)
    for g in GROUPS:
        for k, v in one[g].loss.state_dict().items():
            assert torch.equal(v, two[g].loss.state_dict()[k]), (g, k)


def test_the_logged_losses(short_runs):
    """The default teacher term (loss.teacher_weight=8) is logged for the followers only; the
    pre-tanh penalty is part of each group's actor loss."""
    history, plain = short_runs["a"]["history"], short_runs["plain"]["history"]
    taught = [r["loss/followers/teacher"] for r in history if "loss/followers/teacher" in r]
    assert taught and all(0.0 < v < 4.0 for v in taught)  # a mean square of [-1, 1] gaps
    assert not any("loss/leader/teacher" in r for r in history)
    for g in ("leader", "followers"):
        with_penalty = [r[f"loss/{g}/actor"] for r in history if f"loss/{g}/actor" in r]
        without = [r[f"loss/{g}/actor"] for r in plain if f"loss/{g}/actor" in r]
        assert with_penalty and with_penalty != without


def test_snapshots_set_the_deployed_weights_without_changing_training(short_runs):
    a, current = short_runs["a"], short_runs["current"]
    # 120 frames, average_fraction 0.6: the window starts at 48 frames, the last two count
    assert [s["frames"] for s in a["snapshots"]] == [80, 120]
    assert current["snapshots"] == []
    for g in ("leader", "followers"):
        for k, v in a["actors"][g].items():
            mean = torch.stack([s["actors"][g][k] for s in a["snapshots"]]).mean(0)
            torch.testing.assert_close(v, mean)
            assert torch.equal(
                current["actors"][g][k], current["losses"][g][f"actor_network_params.{k}"]
            )
    assert untimed(a["history"]) == untimed(current["history"])


# ----------------------------------------------------------------------------- time budget
def test_the_time_budget_keeps_the_classical_rows_time_for_the_report(tmp_path, capsys):
    out = tmp_path / "run"
    ckpt = run_here(
        out,
        *TINY,
        "collector.total_frames=100000",
        "train.time_budget_s=0.001",  # exhausted after the first iteration
        "eval.interval_frames=0",
        "eval.render=false",
        "logger.backend=none",
    )
    assert ckpt["counters"]["frames"] == 40  # one iteration, then the budget stops it
    timing = json.loads((out / "timing.json").read_text())
    budget = timing["budget"]
    assert budget["budget_s"] == 0.001
    assert budget["report_reserve_measured_s"] > 0  # the classical rows, timed before training
    assert timing["run_s"] >= timing["train_time_s"] + timing["report_s"]
    assert "run: " in capsys.readouterr().out
    results = json.loads((out / "results.json").read_text())
    assert [r["policy"] for r in results] == [
        "ddpg",
        "ddpg + shield",
        "classical",
        "classical + shield",
    ]
    assert "Budget: 0 s for the whole run" in (out / "report.md").read_text()


def test_a_time_budget_without_classical_rows_warns_that_it_keeps_no_reserve(tmp_path):
    out = tmp_path / "run"
    with warnings.catch_warnings(record=True) as caught:
        warnings.simplefilter("always")
        run_here(out, *SHORT, "train.time_budget_s=600", "eval.compare_classical=false")
    assert any("keeps no reserve for the report" in str(w.message) for w in caught)
    timing = json.loads((out / "timing.json").read_text())
    assert timing["budget"]["report_reserve_measured_s"] == 0.0
