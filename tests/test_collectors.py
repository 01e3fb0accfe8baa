"""The recipe's collectors beyond the in-process one (``formation.training.collectors``): K env
processes with TorchRL's ``MultiSyncCollector`` / ``MultiAsyncCollector``, and Ray's
``RayCollector``. Worker processes start by spawning (each imports torch and TorchRL), so each
collector here costs seconds before its first batch; the longer runs are marked slow."""

import dataclasses
import importlib.util
import json
import pickle
from pathlib import Path

import pytest
import torch
from recipe_runs import SHORT, config, recipe, untimed
from recipe_runs import run_here as recipe_run_here

from formation.models import GROUPS
from formation.training.collectors import (
    CollectorOptions,
    EnvFactory,
    PolicyFactory,
    make_collector,
    update_weights,
    worker_seed,
)
from formation.training.learner import annealing_steps, update_groups
from formation.training.schema import collector_options
from formation.training.teacher import TEACHER_KEY


def run_here(out: Path, *overrides: str) -> dict:
    """A short run of the recipe in this process; returns its checkpoint."""
    return recipe_run_here(out, *SHORT, *overrides)


# ----------------------------------------------------------------------------- no process
def test_the_defaults_are_the_in_process_collector():
    options = collector_options(config())
    assert options == CollectorOptions()
    assert options.in_process and options.ray.address is None
    assert options.ray.remote_config() == {"num_cpus": 1.0, "num_gpus": 0.0}
    two = collector_options(config("collector.workers=2", "collector.ray.memory_mb=512"))
    assert not two.in_process
    assert two.ray.remote_config()["memory"] == 512 * 1024**2


def test_worker_seeds_differ_by_run_seed_and_by_iteration():
    seeds = {worker_seed(s, i) for s in range(3) for i in (0, 1, 100)}
    assert len(seeds) == 9
    assert worker_seed(0, 0) == worker_seed(0, 0)


def test_the_factories_pickle_and_build_the_trainers_structure():
    """TorchRL's workers receive the factories pickled; the policy they build has the
    trainer's parameters and buffers (what the weight sync sends), and building it draws
    nothing from the caller's random stream."""
    cfg = config(*SHORT)
    torch.manual_seed(0)
    env, _, explore = recipe.build(cfg)
    make = recipe.collection(cfg, env, explore)
    env_factory, policy_factory = make.keywords["env_factory"], make.keywords["policy_factory"]
    assert isinstance(env_factory, EnvFactory) and isinstance(policy_factory, PolicyFactory)
    for factory in (env_factory, policy_factory):
        assert pickle.loads(pickle.dumps(factory)) == factory
    state = torch.get_rng_state()
    built = policy_factory()
    assert torch.equal(torch.get_rng_state(), state)
    from tensordict import TensorDict

    ours, theirs = TensorDict.from_module(explore), TensorDict.from_module(built)
    assert set(ours.keys(True, True)) == set(theirs.keys(True, True))
    assert any("sigma" in "".join(k) for k in ours.keys(True, True))
    worker_env = env_factory()
    assert worker_env.batch_size == torch.Size([4])  # env.num_envs / workers
    assert TEACHER_KEY in worker_env.observation_spec.keys(True)
    resumed = dataclasses.replace(env_factory, steps_taken=30)()  # where the noise's fade is
    assert resumed.base_env.steps_taken == 30 and worker_env.base_env.steps_taken == 0


# ----------------------------------------------------------------------------- 2 processes
def _collect_and_learn(cfg) -> list:
    """3 iterations of a MultiSyncCollector of 2 processes with 2 updates per group after each
    (the recipe's loop, pared down); checks every batch and returns them."""
    torch.manual_seed(cfg.seed)
    env, learners, explore = recipe.build(cfg)
    collector = recipe.collection(cfg, env, explore)(
        total_frames=120, init_random_frames=40, iteration=0
    )
    batches = []
    try:
        for i, batch in enumerate(collector):
            assert batch.batch_size == torch.Size([2, 2, 10])  # workers, envs each, steps
            labels = batch[TEACHER_KEY]  # the teacher's labels, from the workers' envs
            assert labels.abs().max() <= 1.0 and labels.abs().sum() > 0
            first = batch["followers", "observation"][:, :, 0]
            assert not torch.equal(first[0], first[1])  # the workers' envs are seeded apart
            if i > 0:  # collected with the weights sent after the previous iteration
                with torch.no_grad():
                    for g in GROUPS:
                        td = batch.select((g, "observation")).clone()
                        learners[g].actor(td)
                        torch.testing.assert_close(td[g, "param"], batch[g, "param"])
            update_groups(learners, batch, learn=i > 0)
            update_weights(collector, explore)
            batches.append(batch.clone())
    finally:
        collector.shutdown()
    assert len(batches) == 3
    return batches


def test_the_workers_envs_start_where_the_training_env_stands():
    """A resumed run's envs have taken steps (the training noise's fade): the workers' factories
    carry the training env's count."""
    cfg = config(*SHORT, "collector.workers=2")
    env, _, explore = recipe.build(cfg)
    env.base_env.steps_taken = 70  # as checkpointing.resume sets it
    collector = recipe.collection(cfg, env, explore)(
        total_frames=120, init_random_frames=40, iteration=7
    )
    try:
        assert [f.steps_taken for f in collector.create_env_fn] == [70, 70]
    finally:
        collector.shutdown()


def test_two_sync_workers_collect_with_the_trainers_weights_the_same_twice():
    """Each iteration stacks both workers' batches; after an update the workers act with the
    trainer's weights (the batch's pre-tanh outputs are the trainer's actors' on its
    observations); the same seed collects the same batches again."""
    cfg = config(*SHORT, "collector.workers=2")
    first, again = _collect_and_learn(cfg), _collect_and_learn(cfg)
    for a, b in zip(first, again, strict=True):
        # ("collector", "traj_ids") come from one counter the workers share, in the order they
        # reach it; no loss or log reads them
        a, b = (x.exclude(("collector", "traj_ids")) for x in (a, b))
        differ = [k for k, v in a.items(True, True) if not torch.equal(v, b[k])]
        assert not differ, differ


@pytest.mark.slow
def test_two_sync_workers_train_the_same_with_the_same_seed(tmp_path):
    """The recipe twice with 2 sync workers: the same history, the same networks."""
    a, again = (run_here(tmp_path / name, "collector.workers=2") for name in ("a", "again"))
    assert a["counters"]["frames"] == 120
    assert untimed(a["history"]) == untimed(again["history"])
    for g in GROUPS:
        for k, v in a["losses"][g].items():
            assert torch.equal(v, again["losses"][g][k]), k
    assert any("loss/followers/teacher" in row for row in a["history"])


@pytest.mark.slow
def test_async_workers_train_to_the_total_frames(tmp_path):
    ckpt = run_here(tmp_path / "async", "collector.workers=2", "collector.sync=false")
    assert ckpt["counters"]["frames"] == 120
    assert ckpt["counters"]["iteration"] == 3  # each iteration one worker's 40 frames
    assert any("loss/leader/value" in row for row in ckpt["history"])


@pytest.mark.slow
def test_a_two_worker_run_resumes(tmp_path):
    """A resume restarts the workers' envs from seeds of the run seed and the iteration it is
    at: the same checkpoint resumed twice gives the same run."""
    first = tmp_path / "first"
    run_here(first, "collector.workers=2", "collector.total_frames=80")
    resumed = [
        run_here(
            tmp_path / f"resumed{i}",
            "collector.workers=2",
            f"checkpoint.resume={first / 'checkpoint.pt'}",
        )
        for i in range(2)
    ]
    ckpt = torch.load(first / "checkpoint.pt", weights_only=True)
    for again in resumed:
        assert again["counters"]["frames"] == 120
        assert again["history"][: len(ckpt["history"])] == ckpt["history"]
    assert untimed(resumed[0]["history"]) == untimed(resumed[1]["history"])
    assert json.loads((tmp_path / "resumed0" / "timing.json").read_text())["gradient_updates"] == 4


# ----------------------------------------------------------------------------- Ray
@pytest.mark.slow
def test_ray_workers_train_on_a_local_cluster(tmp_path):
    ray = pytest.importorskip("ray")
    ray.init(num_cpus=2, include_dashboard=False)
    try:
        ckpt = run_here(tmp_path / "ray", "collector.backend=ray", "collector.workers=2")
    finally:
        ray.shutdown()
    assert ckpt["counters"]["frames"] == 120
    assert any("loss/followers/teacher" in row for row in ckpt["history"])


def test_ray_is_named_when_missing(monkeypatch):
    if importlib.util.find_spec("ray") is not None:
        real = importlib.util.find_spec
        monkeypatch.setattr(
            importlib.util, "find_spec", lambda name, *a: None if name == "ray" else real(name, *a)
        )
    options = CollectorOptions(workers=2, backend="ray")
    with pytest.raises(ImportError, match=r"pip install -e \"\.\[distributed\]\""):
        make_collector(
            options,
            None,
            None,
            env_factory=None,
            policy_factory=None,
            frames_per_batch=40,
            total_frames=40,
            init_random_frames=0,
            seed=0,
        )


def test_annealing_steps_match_the_learners():
    assert annealing_steps(10, 0.6) == 6 and annealing_steps(1, 0.1) == 1
