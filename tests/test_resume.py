"""Kill and resume: a recipe run SIGKILLed while it writes checkpoints, resumed from the last
one, ends with the weights and the history of the run that was never interrupted."""

from __future__ import annotations

import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import torch

from formation.checkpoint import CheckpointError, load_checkpoint

ROOT = Path(__file__).resolve().parents[1]
RECIPE = ROOT / "recipes" / "ddpg_formation.py"
TOTAL_FRAMES = 800
TINY = [
    "seed=3",
    "threads=1",
    "env.num_envs=4",
    "collector.frames_per_batch=40",
    f"collector.total_frames={TOTAL_FRAMES}",
    "collector.init_random_frames=80",
    "buffer.batch_size=32",
    "optim.updates_per_batch=2",
    "network.num_cells=32",
    "eval.interval_frames=0",
    "eval.snapshot_interval_frames=200",
    "eval.formations=[]",
    "eval.compare_classical=false",
    "eval.render=false",
    "shield.report_rows=false",
    "checkpoint.interval_frames=40",
    "buffer.memory_size=500",
    "logger.backend=none",
    "logger.progress_bar=false",
    "train.time_budget_s=0",
    "env.config.randomization.training_noise_fade_start=50",  # the fade runs across the kill
    "env.config.randomization.training_noise_fade_end=150",
]
ENV = {**os.environ, "WANDB_MODE": "disabled", "MPLBACKEND": "Agg"}


def run(*args: str, timeout: float = 300) -> None:
    proc = subprocess.run(
        [sys.executable, str(RECIPE), *TINY, *args],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=timeout,
        env=ENV,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]


def frames_in(path: Path) -> int:
    try:
        return load_checkpoint(path)["counters"]["frames"]
    except CheckpointError:
        return 0  # not written yet


def kill_while_checkpointing(folder: Path, after_frames: int) -> int:
    """Starts the run, SIGKILLs it once a checkpoint of at least ``after_frames`` frames is on
    disk (it writes one every iteration, so it is killed while writing them); returns the
    frames of the checkpoint it left."""
    proc = subprocess.Popen(
        [sys.executable, str(RECIPE), *TINY, f"output_dir={folder}"],
        cwd=ROOT,
        stdout=subprocess.DEVNULL,
        stderr=subprocess.DEVNULL,
        env=ENV,
    )
    try:
        deadline = time.monotonic() + 300
        while frames_in(folder / "checkpoint.pt") < after_frames:
            assert proc.poll() is None, "the run ended before it could be killed"
            assert time.monotonic() < deadline, "no checkpoint in time"
            time.sleep(0.05)
        os.kill(proc.pid, signal.SIGKILL)
        proc.wait(timeout=60)
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == -signal.SIGKILL
    left = frames_in(folder / "checkpoint.pt")  # whole: written atomically
    assert after_frames <= left < TOTAL_FRAMES
    return left


def tensors(tree, prefix=()):
    if isinstance(tree, dict):
        for key, value in tree.items():
            yield from tensors(value, (*prefix, str(key)))
    elif isinstance(tree, list | tuple):
        for i, value in enumerate(tree):
            yield from tensors(value, (*prefix, str(i)))
    elif isinstance(tree, torch.Tensor):
        yield prefix, tree


def without_times(rows: list[dict]) -> list[dict]:
    return [{k: v for k, v in row.items() if "time" not in k} for row in rows]


def test_a_killed_run_resumes_to_the_uninterrupted_run(tmp_path):
    whole, killed = tmp_path / "whole", tmp_path / "killed"
    run(f"output_dir={whole}")
    left = kill_while_checkpointing(killed, after_frames=TOTAL_FRAMES // 2)
    run(f"output_dir={killed}", f"checkpoint.resume={killed / 'checkpoint.pt'}")
    a, b = load_checkpoint(whole / "checkpoint.pt"), load_checkpoint(killed / "checkpoint.pt")
    assert a["counters"]["frames"] == b["counters"]["frames"] == TOTAL_FRAMES
    assert without_times(a["history"]) == without_times(b["history"])
    assert len(a["history"]) == TOTAL_FRAMES // 40 and left < TOTAL_FRAMES
    for key in ("actors", "losses", "optimizers", "sigma", "snapshots"):
        mine, theirs = dict(tensors(a[key])), dict(tensors(b[key]))
        assert mine.keys() == theirs.keys(), key
        for name, value in mine.items():
            assert torch.equal(value, theirs[name]), (key, name)
    for group in ("leader", "followers"):  # the replay buffers' stored transitions
        mine, theirs = a["buffers"][group]["_storage"], b["buffers"][group]["_storage"]
        stored = mine["_len"]
        assert stored == theirs["_len"] == 500  # full: the buffer wrapped round
        for name, value in mine["_storage"].items():
            assert torch.equal(value[:stored], theirs["_storage"][name][:stored]), name
    assert not [p.name for p in killed.iterdir() if p.name.endswith(".tmp")]
