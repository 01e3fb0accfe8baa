"""Cost of the recipe's teacher labels
(:class:`formation.training.teacher.ClassicalFollowerLabels`).

    python benchmarks/teacher_labels.py                 # 64 envs, the recipe's training env
    python benchmarks/teacher_labels.py --envs 256 --threads 1

Two numbers, on the recipe's training env (``recipes/ddpg_formation.yaml``'s ``env`` section:
its formation and its ``config``):

* labelling one batch: :meth:`~formation.control.classical.ClassicalController.follower_actions`
  on states of a rollout (the classical followers drive, with noise, so that obstacles are met;
  with ``--checkpoint``, the states a trained recipe policy visits with noise 0.2 on its
  actions, as in training late in a run);
* a partial reset of ``--reset`` envs of the batch through the labelled ``TransformedEnv``
  (the env's own reset included), and the same reset of the bare env; the difference is what
  the labels add to a reset.

Each number is the best of ``--repeats`` passes, in ms. Not a test; run it on an idle machine.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch
import yaml
from torchrl.envs import TransformedEnv
from torchrl.envs.utils import step_mdp

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from formation.config import EnvConfig  # noqa: E402
from formation.control.classical import ClassicalController  # noqa: E402
from formation.models import load_policy  # noqa: E402
from formation.sim.env import FormationEnv  # noqa: E402
from formation.training.teacher import ClassicalFollowerLabels  # noqa: E402


def best_ms(fn, repeats: int) -> float:
    best = float("inf")
    for _ in range(repeats):
        t0 = time.perf_counter()
        fn()
        best = min(best, time.perf_counter() - t0)
    return best * 1e3


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--envs", type=int, default=64)
    parser.add_argument("--reset", type=int, default=4, help="envs of a partial reset")
    parser.add_argument("--states", type=int, default=30, help="rollout states labelled")
    parser.add_argument("--repeats", type=int, default=5)
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument(
        "--checkpoint", default=None, help="a recipe checkpoint whose policy drives the rollout"
    )
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    cfg = yaml.safe_load((ROOT / "recipes" / "ddpg_formation.yaml").read_text())["env"]
    # env.config: EnvConfig's groups (a YAML before the grouping: the flat env.overrides)
    config = EnvConfig().replace(**(cfg.get("config") or cfg.get("overrides") or {}))
    base = FormationEnv(cfg["formation"], num_envs=args.envs, seed=0, config=config)
    controller = ClassicalController(base)
    gen = torch.Generator().manual_seed(0)
    policy = load_policy(args.checkpoint, base) if args.checkpoint else None
    td, states = base.reset(), []
    for t in range(10 * args.states):
        if policy is None:
            noise = torch.rand(*td["followers", "slot"].shape, generator=gen) * 2 - 1
            td["followers", "action"] = 0.7 * controller.follower_actions(td) + 0.3 * noise
            td["leader", "action"] = torch.rand(args.envs, 1, 1, generator=gen) * 2 - 1
        else:
            with torch.no_grad():
                td = policy(td)
            for group in ("leader", "followers"):
                action = td[group, "action"]
                noise = torch.randn(action.shape, generator=gen)
                td[group, "action"] = (action + 0.2 * noise).clamp(-1, 1)
        td = step_mdp(base.step(td))
        if t % 10 == 0:
            states.append(td.clone())

    def label_all():
        for state in states:
            controller.follower_actions(state)

    labelled = TransformedEnv(base, ClassicalFollowerLabels(base))
    request = labelled.reset()
    mask = torch.zeros(args.envs, 1, dtype=torch.bool)
    mask[:: max(args.envs // args.reset, 1)] = True
    request.set("_reset", mask)
    rows = {
        "label one batch (ms)": best_ms(label_all, args.repeats) / len(states),
        "partial reset, labelled (ms)": best_ms(
            lambda: [labelled.reset(request.clone()) for _ in range(10)], args.repeats
        )
        / 10,
        "partial reset, bare env (ms)": best_ms(
            lambda: [base.reset(request.clone()) for _ in range(10)], args.repeats
        )
        / 10,
    }
    print(
        f"# {platform.processor() or platform.machine()}, torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, {args.envs} envs, partial reset of "
        f"{int(mask.sum())}"
    )
    print(json.dumps({k: round(v, 1) for k, v in rows.items()}, indent=2))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
