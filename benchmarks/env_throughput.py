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

``--scaling`` instead times ``env.step`` on an empty map for large formations (243:
``Formation.recursive(5)``, 729: ``Formation.recursive(6)``, on a map large enough for them),
the vehicle search over all pairs against the grid (:mod:`formation.sim.neighbours`): two envs
with one seed, stepped in alternating blocks from a reset, so that a machine whose speed
drifts drifts for both; the two must step bit for bit alike. ``--crossover`` times the
collision check and the neighbour block alone both ways for formations of 27 to 243 vehicles
(the first vehicles of ``Formation.recursive(5)``), where the pairwise path's break-even lies.

    python benchmarks/env_throughput.py --scaling --threads 1
    python benchmarks/env_throughput.py --scaling --cells 27x64 243x64 729x16 --rounds 7
    python benchmarks/env_throughput.py --crossover --threads 1
"""

from __future__ import annotations

import argparse
import json
import platform
import statistics
import sys
import time
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from formation import Formation, FormationEnv  # noqa: E402
from formation.sim.collisions import collision_codes  # noqa: E402
from formation.sim.neighbours import GRID_MIN_VEHICLES, forced_search, use_grid  # noqa: E402
from formation.sim.sensing import neighbour_features, pairwise_offsets  # noqa: E402

FORMATIONS = {3: "paper-3", 9: "paper-9", 27: "recursive-27", 81: "recursive-81"}
LARGE = {243: 5, 729: 6}
"""Formations of ``Formation.recursive(depth)`` beyond the presets, by number of vehicles."""
MAP_HALF_SIZE = {243: 500.0, 729: 1000.0}
"""m: maps that large formations fit in (the default map is 250 m)."""
SCALING_CELLS = ((27, 64), (27, 256), (81, 64), (243, 64), (729, 16), (729, 64))


def formation_for(vehicles: int) -> Formation:
    if vehicles in FORMATIONS:
        return Formation.preset(FORMATIONS[vehicles])
    if vehicles in LARGE:
        return Formation.recursive(LARGE[vehicles])
    known = sorted([*FORMATIONS, *LARGE])
    raise SystemExit(f"no formation of {vehicles} vehicles; choose from {known}")


def make_env(
    vehicles: int, num_envs: int, device: str = "cpu", obstacles=None, seed: int = 0
) -> FormationEnv:
    """The benchmark's env of ``vehicles``; large formations get a map they fit in."""
    world = {"map_half_size": MAP_HALF_SIZE[vehicles]} if vehicles in MAP_HALF_SIZE else {}
    return FormationEnv(
        formation_for(vehicles),
        num_envs=num_envs,
        obstacles=obstacles,
        seed=seed,
        device=device,
        world=world,
    )


def small_actions(env: FormationEnv, td, device: str) -> None:
    """Fixed random controls in [-0.1, 0.1]: the formations drive on without ending in the
    first steps."""
    gen = torch.Generator(device=device).manual_seed(0)
    for group in ("leader", "followers"):
        shape = env.full_action_spec[group, "action"].shape
        td[group, "action"] = (torch.rand(shape, generator=gen, device=device) * 2 - 1) * 0.1


def env_throughput(
    vehicles: int,
    num_envs: int,
    steps: int,
    device: str = "cpu",
    warmup: int = 3,
    obstacles=None,
) -> dict:
    """Times ``steps`` calls of ``env.step`` with fixed random actions in [-0.1, 0.1]
    (``obstacles`` as :class:`~formation.sim.env.FormationEnv` takes it; ``[]``: an empty
    map)."""
    env = make_env(vehicles, num_envs, device, obstacles)
    td = env.reset()
    small_actions(env, td, device)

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
    env = make_env(vehicles, num_envs, device)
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


def search_scaling(
    vehicles: int, num_envs: int, steps: int, rounds: int = 5, device: str = "cpu"
) -> dict:
    """µs per vehicle-step of ``env.step`` on an empty map, pairwise search against the grid.

    Two envs of one seed take the same small fixed actions; each round resets both and times
    ``steps`` steps of one, then of the other (which goes first alternates). Returns the
    median of the rounds for each path, and which path the default takes.
    """
    envs, tds = {}, {}
    for path in ("pairwise", "grid"):
        envs[path] = make_env(vehicles, num_envs, device, obstacles=[])
    times = {"pairwise": [], "grid": []}
    for r in range(rounds):
        order = ("pairwise", "grid") if r % 2 == 0 else ("grid", "pairwise")
        for path in order:
            env = envs[path]
            with forced_search(path):
                td = env.reset()
                small_actions(env, td, device)
                td.pop("next", None)
                env.step(td)  # a warm-up step, untimed

                def one_step(env=env, td=td) -> None:
                    td.pop("next", None)
                    env.step(td)

                elapsed = _timed(one_step, steps, 0, device)
                tds[path] = td
            times[path].append(1e6 * elapsed / (steps * num_envs * vehicles))
    a, b = tds["pairwise"]["next"], tds["grid"]["next"]
    if not all(torch.equal(a[key], b[key]) for key in a.keys(True, True)):
        raise AssertionError(f"{vehicles} vehicles: the grid stepped otherwise than the pairs")
    return {
        "vehicles": vehicles,
        "num_envs": num_envs,
        "steps": steps,
        "rounds": rounds,
        "us_pairwise": statistics.median(times["pairwise"]),
        "us_grid": statistics.median(times["grid"]),
        "default": "grid" if use_grid(vehicles) else "pairwise",
    }


def search_crossover(
    sizes: list[int], num_envs: int, rounds: int = 9, warm_steps: int = 20
) -> list[dict]:
    """µs per vehicle of the collision check and the neighbour block, pairwise and grid, for
    the first ``n`` vehicles of ``Formation.recursive(5)`` after ``warm_steps`` steps."""
    env = make_env(243, num_envs, obstacles=[])
    td = env.reset()
    small_actions(env, td, "cpu")
    for _ in range(warm_steps):
        old = env.position
        td.pop("next", None)
        env.step(td)
    return [_crossover_row(env, old, n, rounds) for n in sizes]


def _crossover_row(env: FormationEnv, old: torch.Tensor, n: int, rounds: int) -> dict:
    """:func:`search_crossover` for the first ``n`` vehicles of ``env``'s state."""
    b = env.num_envs
    old_pos, pos = old[:, :n].contiguous(), env.position[:, :n].contiguous()
    heading = env.heading[:, :n].contiguous()
    discs, surface = env.obstacles, torch.full((b, n), 1e9)
    cfg, r, half = env.config, env.config.vehicles.vehicle_radius, env.config.world.map_half_size

    def check(path: str) -> None:
        with forced_search(path):
            pairwise = pairwise_offsets(pos) if path == "pairwise" else None
            collision_codes(old_pos, pos, discs, surface, pairwise, r, half)
            neighbour_features(pos, heading, cfg, pairwise)

    times = {"pairwise": [], "grid": []}
    for k in range(rounds):
        for path in ("pairwise", "grid") if k % 2 == 0 else ("grid", "pairwise"):
            times[path].append(1e6 * _timed(lambda p=path: check(p), 3, 1, "cpu") / 3)
    return {
        "vehicles": n,
        "num_envs": b,
        "us_pairwise": statistics.median(times["pairwise"]) / (b * n),
        "us_grid": statistics.median(times["grid"]) / (b * n),
    }


def _scaling_main(args) -> list[dict]:
    cells = [tuple(int(v) for v in c.split("x")) for c in args.cells] or SCALING_CELLS
    print(
        "| vehicles | envs | µs/vehicle-step, pairwise | µs/vehicle-step, grid | default |"
        " default / 27 vehicles (cheapest) |"
    )
    print("|---|---|---|---|---|---|")
    rows, base = [], None
    for n, b in cells:
        steps = args.steps or max(3, min(20, int(2e5 // (n * b))))
        row = search_scaling(n, b, steps, args.rounds, args.device)
        own = row["us_grid"] if row["default"] == "grid" else row["us_pairwise"]
        if n == 27:  # the cheapest 27-vehicle cell so far is the reference
            base = own if base is None else min(base, own)
        ratio = f"{own / base:.2f}x" if base else "-"
        print(
            f"| {n} | {b} | {row['us_pairwise']:.2f} | {row['us_grid']:.2f} | "
            f"{row['default']} | {ratio} |",
            flush=True,
        )
        rows.append(row)
    return rows


def _crossover_main(args) -> list[dict]:
    sizes = args.vehicles if args.vehicles != [3, 9, 27] else [27, 54, 81, 108, 135, 162, 243]
    if not all(2 <= n <= 243 for n in sizes):
        raise SystemExit("--crossover takes formations of 2 to 243 vehicles")
    b = args.envs[0] if args.envs != [1, 64, 1024, 4096] else 64
    print(f"collision check + neighbour block, {b} envs (grid from {GRID_MIN_VEHICLES} vehicles)\n")
    print("| vehicles | µs/vehicle, pairwise | µs/vehicle, grid | grid / pairwise |")
    print("|---|---|---|---|")
    rows = search_crossover(sizes, b, args.rounds)
    for row in rows:
        print(
            f"| {row['vehicles']} | {row['us_pairwise']:.3f} | {row['us_grid']:.3f} | "
            f"{row['us_grid'] / row['us_pairwise']:.2f} |",
            flush=True,
        )
    return rows


def main(argv: list[str] | None = None) -> int:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--vehicles", type=int, nargs="+", default=[3, 9, 27])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=None, help="timed steps per cell")
    parser.add_argument("--device", default="cpu")
    parser.add_argument("--threads", type=int, default=0, help="torch threads (0: default)")
    parser.add_argument("--no-vmas", action="store_true", help="skip the VMAS columns")
    parser.add_argument("--out", type=Path, default=None, help="write the rows as JSON")
    parser.add_argument(
        "--scaling", action="store_true", help="large formations: pairwise search vs the grid"
    )
    parser.add_argument(
        "--crossover", action="store_true", help="the vehicle search alone, 27 to 243 vehicles"
    )
    parser.add_argument(
        "--cells", nargs="*", default=[], help="--scaling cells VEHICLESxENVS (default: a set)"
    )
    parser.add_argument("--rounds", type=int, default=5, help="alternating rounds (medians)")
    args = parser.parse_args(argv)
    if args.threads:
        torch.set_num_threads(args.threads)
    if args.scaling or args.crossover:
        print(
            f"# Vehicle search ({platform.processor() or platform.machine()}, "
            f"{torch.get_num_threads()} torch threads, device {args.device}, "
            f"torch {torch.__version__}, empty map)\n"
        )
        rows = _scaling_main(args) if args.scaling else _crossover_main(args)
        if args.out:
            args.out.parent.mkdir(parents=True, exist_ok=True)
            args.out.write_text(json.dumps(rows, indent=1))
        return 0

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
