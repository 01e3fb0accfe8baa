"""Reference throughput of VMAS's ``navigation`` scenario, to put our own env's numbers beside.

VMAS (https://github.com/proroklab/VectorizedMultiAgentSimulator) is the best-known batched
multi-agent simulator on PyTorch. Its batch (environment) axis is a tensor dimension, but its
*agent* axis is not: ``Environment.step`` loops in Python over agents (setting actions, then
reading observation, reward and info per agent), ``World.step`` loops over entities for forces
and integration and over entity *pairs* to gather collision candidates (``navigation`` has
2 entities per agent: the agent and its goal), and each agent's LiDAR is cast separately. Its
cost per step therefore grows with the number of agents even at a fixed batch size, which is
exactly what this project's env avoids (the vehicle axis is a tensor dimension).

Two measurements:

* :func:`vmas_throughput`: the raw simulator, ``env.step(list_of_actions)``;
* :func:`vmas_torchrl_throughput`: the same scenario through TorchRL's ``VmasEnv`` wrapper,
  ``env.rand_action`` + ``env.step_and_maybe_reset`` on a TensorDict, i.e. with the same
  TensorDict overhead as a TorchRL env of our own stepped the same way.

Both count *agent-steps per second*: ``num_envs * n_agents * steps / seconds``. A fresh batched
random action in [-1, 1] is drawn at every step (its cost is included, as it is in
``EnvBase.rand_step``). Resets are not timed: the raw loop never resets (``navigation`` with no
``max_steps`` only ends when every agent sits on its goal, which random actions do not do),
and the wrapper loop resets only envs that are done.

Threads: on a 2-core machine, call ``torch.set_num_threads(1)`` first (the CLI does, by
default). With 2 intra-op threads, any other busy process stalls every parallel kernel and a
measurement comes out up to 15x low; measure our own env the same way.

Usage::

    pip install -e ".[bench]"
    python benchmarks/vmas_reference.py                       # the full table
    python benchmarks/vmas_reference.py --agents 3 9 --envs 64 --steps 100

From another benchmark::

    from benchmarks.vmas_reference import vmas_throughput
    sps = vmas_throughput(n_agents=9, num_envs=1024, steps=50, seed=0)
"""

from __future__ import annotations

import argparse
import platform
import time

import torch

_MISSING = (
    "VMAS is not installed: the VMAS reference benchmark needs it. "
    'Install it with `pip install -e ".[bench]"` (or `pip install vmas`).'
)

SCENARIO = "navigation"


def spawn_half_width(n_agents: int) -> float:
    """Half-width of ``navigation``'s spawn box: a quarter of VMAS's default density (4 agents
    and their goals in a 2 x 2 box), at every ``n_agents``. With the default box, 27 agents +
    27 goals barely fit and VMAS's rejection sampling at reset takes very long (it warns)."""
    return 2.0 * max(1.0, (n_agents / 4) ** 0.5)


def _scenario_kwargs(n_agents: int, kwargs: dict) -> dict:
    half = spawn_half_width(n_agents)
    return {"world_spawning_x": half, "world_spawning_y": half, **kwargs}


def _import_vmas():
    try:
        import vmas
    except ImportError as err:  # pragma: no cover - depends on the environment
        raise ImportError(_MISSING) from err
    return vmas


def _check_args(n_agents: int, num_envs: int, steps: int, warmup: int) -> None:
    if n_agents < 1 or num_envs < 1 or steps < 1 or warmup < 0:
        raise ValueError(
            f"need n_agents >= 1, num_envs >= 1, steps >= 1, warmup >= 0; got "
            f"n_agents={n_agents}, num_envs={num_envs}, steps={steps}, warmup={warmup}"
        )


def vmas_throughput(
    n_agents: int,
    num_envs: int,
    steps: int,
    seed: int = 0,
    *,
    warmup: int = 5,
    max_seconds: float | None = None,
    device: str = "cpu",
    **scenario_kwargs,
) -> float:
    """Agent-steps per second of VMAS's raw ``navigation`` scenario.

    Args:
        n_agents: agents per environment.
        num_envs: environments stepped in one batch.
        steps: timed steps (after ``warmup`` untimed ones); at most ``steps`` when
            ``max_seconds`` is given.
        seed: seed of VMAS's environment and of the random actions.
        warmup: untimed steps before timing starts.
        max_seconds: stop timing after the first step that ends past this many seconds (at
            least one step is timed); ``None`` times all ``steps``.
        device: torch device of the simulation.
        **scenario_kwargs: passed to the scenario (e.g. ``n_lidar_rays=12``); by default the
            spawn box grows with ``n_agents`` (:func:`spawn_half_width`).

    Returns:
        ``num_envs * n_agents * steps / elapsed_seconds``.

    Raises:
        ImportError: VMAS is not installed (the message says how to install it).
    """
    _check_args(n_agents, num_envs, steps, warmup)
    vmas = _import_vmas()
    env = vmas.make_env(
        SCENARIO,
        num_envs=num_envs,
        device=device,
        continuous_actions=True,
        seed=seed,
        n_agents=n_agents,
        **_scenario_kwargs(n_agents, scenario_kwargs),
    )
    # make_env has already reset every env (seeded); a second reset would only cost time.
    action_dim = env.get_agent_action_size(env.agents[0])
    gen = torch.Generator(device=device).manual_seed(seed)

    def one_step() -> None:
        # One batched draw for all agents, split into the per-agent list VMAS wants.
        u = torch.rand(n_agents, num_envs, action_dim, generator=gen, device=device) * 2 - 1
        env.step(list(u.unbind(0)))

    for _ in range(warmup):
        one_step()
    return _timed(one_step, steps, max_seconds) * num_envs * n_agents


def vmas_torchrl_throughput(
    n_agents: int,
    num_envs: int,
    steps: int,
    seed: int = 0,
    *,
    warmup: int = 5,
    max_seconds: float | None = None,
    device: str = "cpu",
    **scenario_kwargs,
) -> float:
    """Agent-steps per second of ``navigation`` through TorchRL's ``VmasEnv`` wrapper.

    Steps with ``env.rand_action(td)`` then ``env.step_and_maybe_reset(td)``, as a TorchRL
    rollout does, so the TensorDict overhead is included.

    Args and Returns: as :func:`vmas_throughput`.

    Raises:
        ImportError: VMAS is not installed.
    """
    _check_args(n_agents, num_envs, steps, warmup)
    _import_vmas()
    from torchrl.envs.libs.vmas import VmasEnv

    env = VmasEnv(
        SCENARIO,
        num_envs=num_envs,
        device=device,
        continuous_actions=True,
        seed=seed,
        n_agents=n_agents,
        **_scenario_kwargs(n_agents, scenario_kwargs),
    )
    torch.manual_seed(seed)  # rand_action samples from the spec with the global generator
    td = env.reset()

    def one_step() -> None:
        nonlocal td
        _, td = env.step_and_maybe_reset(env.rand_action(td))

    for _ in range(warmup):
        one_step()
    sps = _timed(one_step, steps, max_seconds) * num_envs * n_agents
    env.close()
    return sps


def _timed(one_step, steps: int, max_seconds: float | None) -> float:
    """Env-steps per second of ``one_step()``: ``steps`` calls, or fewer once ``max_seconds``
    have passed."""
    start = time.perf_counter()
    done = 0
    while done < steps:
        one_step()
        done += 1
        if max_seconds is not None and time.perf_counter() - start >= max_seconds:
            break
    return done / (time.perf_counter() - start)


def default_steps(n_agents: int, num_envs: int, budget: float = 5e5) -> int:
    """Most timed steps per cell: about ``budget`` agent-steps, clipped to [3, 200] (the CLI
    also stops a column after ``--max-seconds``)."""
    return int(min(200, max(3, budget // (n_agents * num_envs))))


def default_warmup(n_agents: int, num_envs: int) -> int:
    """Untimed steps: 3, or 1 for the big cells, where one step already takes seconds."""
    return 1 if n_agents * num_envs >= 20_000 else 3


def main(argv: list[str] | None = None) -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--agents", type=int, nargs="+", default=[3, 9, 27])
    parser.add_argument("--envs", type=int, nargs="+", default=[1, 64, 1024, 4096])
    parser.add_argument("--steps", type=int, default=None, help="most timed steps per cell")
    parser.add_argument(
        "--max-seconds", type=float, default=4.0, help="timed seconds per column, at most"
    )
    parser.add_argument("--warmup", type=int, default=None, help="default: default_warmup()")
    parser.add_argument("--seed", type=int, default=0)
    parser.add_argument(
        "--threads",
        type=int,
        default=1,
        help="torch.set_num_threads (default 1: with 2 threads on a 2-core machine, any other "
        "busy process makes intra-op parallelism stall and a cell runs up to 15x slower)",
    )
    parser.add_argument("--no-torchrl", action="store_true", help="skip the VmasEnv column")
    args = parser.parse_args(argv)

    _import_vmas()
    torch.set_num_threads(args.threads)
    import vmas

    print(
        f"# VMAS {vmas.__version__} '{SCENARIO}', torch {torch.__version__}, "
        f"{torch.get_num_threads()} threads, {platform.processor() or platform.machine()}"
    )
    print(
        "# agent-steps/s = num_envs * n_agents * steps / s (warm-up excluded); "
        f"each column times at most `max steps` steps or {args.max_seconds:g} s"
    )
    header = f"{'n_agents':>8} {'num_envs':>8} {'max steps':>9} {'vmas':>12}"
    if not args.no_torchrl:
        header += f" {'torchrl VmasEnv':>16}"
    print(header + f" {'cell s':>7}")
    for n in args.agents:
        for b in args.envs:
            steps = args.steps or default_steps(n, b)
            warmup = default_warmup(n, b) if args.warmup is None else args.warmup
            start = time.perf_counter()
            timing = {"warmup": warmup, "max_seconds": args.max_seconds}
            sps = vmas_throughput(n, b, steps, args.seed, **timing)
            row = f"{n:>8} {b:>8} {steps:>9} {sps:>12,.0f}"
            if not args.no_torchrl:
                sps = vmas_torchrl_throughput(n, b, steps, args.seed, **timing)
                row += f" {sps:>16,.0f}"
            print(row + f" {time.perf_counter() - start:>7.1f}", flush=True)


if __name__ == "__main__":
    main()
