"""The env, the classical controller and the recipe on a GPU: run where CUDA is present,
skipped where it is not (the default machines have none)."""

import subprocess
import sys
from pathlib import Path

import pytest
import torch

from formation import FormationEnv
from formation.control.classical import ClassicalController

pytestmark = pytest.mark.skipif(not torch.cuda.is_available(), reason="no CUDA device")
ROOT = Path(__file__).resolve().parents[1]


@pytest.mark.parametrize("formation", ["paper-9", "recursive-81"])
def test_env_and_controller_stay_on_the_gpu(formation):
    env = FormationEnv(formation, num_envs=64, obstacles="bank", seed=0, device="cuda")
    td = env.rollout(50, ClassicalController(env), break_when_any_done=False)
    for key, value in td.items(True, True):
        assert value.device.type == "cuda", key
    assert torch.isfinite(td["next", "followers", "observation"]).all()


def test_the_recipe_trains_on_the_gpu(tmp_path):
    proc = subprocess.run(
        [
            sys.executable,
            str(ROOT / "recipes" / "ddpg_formation.py"),
            "device=cuda",
            "collector.total_frames=1280",
            "collector.init_random_frames=640",
            "eval.interval_frames=0",
            "eval.formations=[paper-3]",
            "eval.num_layouts=4",
            "eval.compare_classical=false",
            "eval.render=false",
            "shield.report_rows=false",
            "logger.backend=none",
            "logger.progress_bar=false",
            "train.time_budget_s=0",
            f"output_dir={tmp_path}",
        ],
        cwd=ROOT,
        capture_output=True,
        text=True,
        timeout=600,
    )
    assert proc.returncode == 0, proc.stderr[-3000:]
    assert (tmp_path / "checkpoint.pt").is_file()
