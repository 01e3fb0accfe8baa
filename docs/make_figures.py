"""Regenerates the figures of the documentation site (run from the repository root).

    python docs/make_figures.py

Writes ``docs/_static/formation.gif`` (an animation of the classical controller driving the
paper-9 formation on bank layout 0, every 4th state) and ``docs/_static/paper9_classical.png``
(the same episode's trajectories). Both are committed; rerun this script when the simulator,
the controller or the renderer changes.
"""

from __future__ import annotations

import sys
from pathlib import Path

import torch

from formation.evaluation.render import animate, plot_trajectories
from formation.evaluation.rollout import record_episode
from formation.sim.events import Event

STATIC = Path(__file__).resolve().parent / "_static"


def main() -> int:
    torch.set_num_threads(1)
    STATIC.mkdir(exist_ok=True)
    episode = record_episode("classical", {"formation": "paper-9"}, layout=0)
    outcome = Event(episode["event"]).name.lower()
    png = plot_trajectories(
        episode,
        STATIC / "paper9_classical.png",
        title=f"classical controller, paper-9, bank layout 0: {outcome} "
        f"after {float(episode['time'][-1]):.1f} s",
    )
    gif = animate(episode, STATIC / "formation.gif", fps=10, stride=4)
    for path in (png, gif):
        print(f"wrote {path} ({path.stat().st_size / 1e6:.2f} MB)")
    return 0


if __name__ == "__main__":
    sys.exit(main())
