"""It learns: a short DDPG run on an obstacle-free map must beat the untrained policy.

Marked slow (a few minutes on 2 CPU cores); run with ``python -m pytest -m slow``.
"""

import json

import pytest
import torch
from test_recipe import run

from formation import EnvConfig, FormationEnv
from formation.evaluation.harness import evaluate
from formation.models import make_policy

pytestmark = pytest.mark.slow

EMPTY = EnvConfig().replace(
    obstacles={"min_obstacles": 0, "max_obstacles": 0}, sensing={"slot_error_scale": 2.0}
)


def test_ddpg_learns_an_obstacle_free_formation(tmp_path):
    out = tmp_path / "learn"
    run(
        f"output_dir={out}",
        "collector.total_frames=256000",
        "+env.config.obstacles.min_obstacles=0",
        "+env.config.obstacles.max_obstacles=0",
        "eval.interval_frames=64000",
        "eval.num_layouts_during_training=20",
        "eval.formations=[paper-3]",
        "eval.num_layouts=20",
        "eval.compare_classical=false",
        "eval.render=false",
        "logger.progress_bar=false",
        timeout=1800,
    )
    trained = json.loads((out / "results.json").read_text())[0]

    torch.manual_seed(0)
    env = FormationEnv("paper-3", num_envs=20, config=EMPTY)
    untrained = evaluate(make_policy(env), "paper-3", config=env.config, num_layouts=20)

    assert untrained["success_rate"] < 0.2
    assert trained["success_rate"] >= 0.8
    settled = trained["formation_error"]["overall"]["settled_rel"]
    assert settled < untrained["formation_error"]["overall"]["settled_rel"]
    assert settled < 0.5
