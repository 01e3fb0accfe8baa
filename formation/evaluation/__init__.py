"""Evaluation: the fixed-bank harness and its metrics (:mod:`~formation.evaluation.harness`),
policy specs (:mod:`~formation.evaluation.policies`), running and recording episodes
(:mod:`~formation.evaluation.rollout`), the comparison table
(:mod:`~formation.evaluation.tables`), the robustness suites beside the bank
(:mod:`~formation.evaluation.suites`), pictures (:mod:`~formation.evaluation.render`, imported
on its own: it loads matplotlib) and the ``python -m formation.evaluate`` command line
(:mod:`~formation.evaluation.cli`)."""

from formation.evaluation.harness import END_KINDS, evaluate
from formation.evaluation.policies import LeaderSwap, resolve_policy
from formation.evaluation.rollout import record_episode, run_episodes
from formation.evaluation.suites import SUITES, SuiteEntry, run_suite, suite_markdown
from formation.evaluation.tables import to_markdown

__all__ = [
    "END_KINDS",
    "evaluate",
    "LeaderSwap",
    "resolve_policy",
    "record_episode",
    "run_episodes",
    "run_suite",
    "SUITES",
    "SuiteEntry",
    "suite_markdown",
    "to_markdown",
]
