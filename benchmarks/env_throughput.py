"""Throughput of FormationEnv through its public ``env.step``, side by side with VMAS.

    python benchmarks/env_throughput.py                       # the full grid, CPU
    python benchmarks/env_throughput.py --envs 1024 --vehicles 9 27 --no-vmas
    python benchmarks/env_throughput.py --device cuda          # on a GPU machine

Vehicle-steps per second = num_envs * vehicles * steps / seconds, TensorDict overhead included,
two ways:

* ``env.step``: fixed small actions, each step on a TensorDict holding both groups' actions and
  no ``"next"`` entry (as a rollout hands it over after ``step_mdp``); episodes rarely end.
* rollout loop: ``env.rand_action`` + ``env.step_and_maybe_reset``, exactly the loop timed for
  VMAS through TorchRL; random actions end episodes often, so partial resets (new obstacle
  layouts) are included.

VMAS's ``navigation`` scenario with as many agents and envs is measured in the same run
(``benchmarks/vmas_reference.py``; ``pip install -e ".[bench]"``), raw and through TorchRL's
``VmasEnv``. Results go to stdout as a Markdown table and, with ``--out``, to JSON.
"""

from __future__ import annotations

import argparse
import json
import platform
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from formation import Formation, FormationEnv  # noqa: E402

FORMATIONS = {3: "paper-3", 9: "paper-9", 27: "recursive-27", 81: "recursive-81"}


def formation_for(vehicles: int) -> Formation:
    if vehicles in FORMATIONS:
        return Formation.preset(FORMATIONS[vehicles])
    raise SystemExit(f"no formation of {vehicles} vehicles; choose from {sorted(FORMATIONS)}")


def env_throughput(
    vehicles: int, num_envs: int, steps: int, device: str = "cpu", warmup: int = 3
) -> dict:
    """Times ``steps`` calls of ``env.step`` with fixed random actions in [-1, 1]."""
    env = FormationEnv(formation_for(vehicles), num_envs=num_envs, seed=0, device=device)
    gen = torch.Generator(device=device).manual_seed(0)
    td = env.reset()
    for group in ("leader", "followers"):
        shape = env.full_action_spec[group, "action"].shape
        # small random controls: the formations drive on without ending in the first steps
        td[group, "action"] = (torch.rand(shape, generator=gen, device=device) * 2 - 1) * 0.1

    def one_step() -> None:
        td.pop("next", None)
        env.step(td)

    elapsed = _timed(one_step, steps, warmup, device)
    return {
        "vehicle_steps_per_s": num_envs * vehicles * steps / elapsed,
        "ms_per_step": 1e3 * elapsed / steps,
    }


def rollout_throughput(
    vehicles: int, num_envs: int, steps: int, device: str = "cpu", warmup: int = 3
) -> float:
    """Vehicle-steps/s of ``rand_action`` + ``step_and_maybe_reset``, VMAS's TorchRL loop."""
    env = FormationEnv(formation_for(vehicles), num_envs=num_envs, seed=0, device=device)
    torch.manual_seed(0)  # rand_action samples from the spec with the global generator
    td = env.reset()

    def one_step() -> None:
        nonlocal td
        _, td = env.step_and_maybe_reset(env.rand_action(td))

    return num_envs * vehicles * steps / _timed(one_step, steps, warmup, device)


def _timed(one_step, steps: int, warmup: int, device: str) -> float:
    """Seconds taken by ``steps`` calls of ``one_step()`` after ``warmup`` untimed ones."""
    for _ in range(warmup):
        one_step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    start = time.perf_counter()
    for _ in range(steps):
        one_step()
    if device.startswith("cuda"):
        torch.cuda.synchronize()
    return time.perf_counter() - start


def default_steps(vehicles: int, num_envs: int, budget: float = 4e5) -> int:
    return int(min(200, max(5, budget // (vehicles * num_envs))))


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--vehicles", type=int, nargs="+", default=[3, 9, 27])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=None, help="timed steps per cell")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--no-vmas", action="store_true", help="skip the VMAS columns")
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)

    vmas = None
    if not args.no_vmas:
        try:
            from benchmarks import vmas_reference as vmas

            vmas._import_vmas()
        except ImportError as err:
            print(f"VMAS columns skipped: {err}", file=sys.stderr)
            vmas = None

    print(
        f"# FormationEnv throughput ({platform.processor() or platform.machine()}, "
        f"{torch.get_num_threads()} torch threads, device {args.device}, "
        f"torch {torch.__version__})\n"
    )
    header = (
        "| vehicles | envs | ours, env.step: vehicle-steps/s | ms/step | µs/vehicle-step |"
        " ours, rollout loop |"
    )
    rule = "|---|---|---|---|---|---|"
    if vmas:
        header += (
            " VMAS raw | VMAS via TorchRL | env.step / VMAS via TorchRL |"
            " rollout loop / VMAS via TorchRL |"
        )
        rule += "---|---|---|---|"
    print(header)
    print(rule)
    rows = []
    for n in args.vehicles:
        for b in args.envs:
            steps = args.steps or default_steps(n, b)
            row = {"vehicles": n, "num_envs": b, "steps": steps, "device": args.device}
            row.update(env_throughput(n, b, steps, args.device))
            row["rollout_vehicle_steps_per_s"] = rollout_throughput(n, b, steps, args.device)
            line = (
                f"| {n} | {b} | {row['vehicle_steps_per_s']:,.0f} | {row['ms_per_step']:.2f} | "
                f"{1e6 / row['vehicle_steps_per_s']:.3f} | "
                f"{row['rollout_vehicle_steps_per_s']:,.0f} |"
            )
            if vmas:
                vsteps = max(5, steps // 4)
                row["vmas_raw"] = vmas.vmas_throughput(n, b, vsteps, device=args.device)
                row["vmas_torchrl"] = vmas.vmas_torchrl_throughput(n, b, vsteps, device=args.device)
                row["ratio_vs_vmas_torchrl"] = row["vehicle_steps_per_s"] / row["vmas_torchrl"]
                row["rollout_ratio_vs_vmas_torchrl"] = (
                    row["rollout_vehicle_steps_per_s"] / row["vmas_torchrl"]
                )
                line += (
                    f" {row['vmas_raw']:,.0f} | {row['vmas_torchrl']:,.0f} | "
                    f"{row['ratio_vs_vmas_torchrl']:.1f}x | "
                    f"{row['rollout_ratio_vs_vmas_torchrl']:.1f}x |"
                )
            print(line, flush=True)
            rows.append(row)
    if args.out:
        args.out.parent.mkdir(parents=True, exist_ok=True)
        args.out.write_text(json.dumps(rows, indent=1))
    return 0


if __name__ == "__main__":
    raise SystemExit(main())
