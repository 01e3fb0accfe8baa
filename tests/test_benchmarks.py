"""The diagnostics under benchmarks/ that the docs' tables come from."""

import importlib.util
from pathlib import Path

import pytest

from formation import FormationEnv
from formation.evaluate import evaluate, resolve_policy

ROOT = Path(__file__).resolve().parents[1]


def _load(name: str):
    spec = importlib.util.spec_from_file_location(name, ROOT / "benchmarks" / f"{name}.py")
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


def test_slot_error_sources_add_up_to_the_settled_error():
    sources = _load("slot_error_sources")
    env = FormationEnv("paper-3", num_envs=1, obstacles="bank")
    parts = sources.error_sources(resolve_policy("classical", env), env)
    samples = sum(parts[s]["samples"] for s in sources.SITUATIONS)
    total = sum(parts[s]["error_sum_m"] for s in sources.SITUATIONS)
    # one episode, two followers with the same settled steps: the sample mean is the
    # evaluation's settled error, and every sample falls in exactly one situation
    result = evaluate("classical", "paper-3", num_layouts=1)
    settled = result["formation_error"]["overall"]["settled_m"]
    steps = round(result["episode_length_s"] / env.config.dt)
    assert samples == 2 * (steps - round(20.0 / env.config.dt) + 1)
    assert parts["leader"]["steps"] == samples // 2 and parts["leader"]["turn_change_sum"] >= 0
    assert total / samples == pytest.approx(settled, rel=1e-5)
    assert parts["slot in an obstacle"]["samples"] + parts["near an obstacle"]["samples"] > 0


def test_slot_error_sources_in_the_open():
    sources = _load("slot_error_sources")
    env = FormationEnv("paper-3", num_envs=2, obstacles=[])
    parts = sources.error_sources(resolve_policy("classical", env), env)
    assert parts["slot in an obstacle"]["samples"] == parts["near an obstacle"]["samples"] == 0
    assert parts["open, parent steady"]["samples"] > 0
