"""Pictures of formations: trajectory plots, GIF animations and single RGB frames.

Drawing only: the episodes come from :func:`formation.evaluation.rollout.record_episode`.

Everything draws on matplotlib's Agg canvas (``Figure`` + ``FigureCanvasAgg``: no screen, no
pyplot, and the user's pyplot backend is left alone) in the world frame (m), with
an equal aspect and the map's bounds. Vehicles are coloured by their tree level: the leader
level 0, its followers level 1, their followers level 2, and so on.

Typical use::

    from formation.evaluation.render import animate, plot_trajectories
    from formation.evaluation.rollout import record_episode

    ep = record_episode("classical", {"formation": "paper-9"}, layout=3)
    plot_trajectories(ep, "paper9_layout3.png")
    animate(ep, "paper9_layout3.gif")
"""

from __future__ import annotations

import math
from collections.abc import Mapping, Sequence
from pathlib import Path

import numpy as np
import torch
from matplotlib.backends.backend_agg import FigureCanvasAgg
from matplotlib.collections import LineCollection, PatchCollection
from matplotlib.colors import to_rgb
from matplotlib.figure import Figure
from matplotlib.patches import Circle
from PIL import Image

from formation.evaluation.rollout import active_discs
from formation.sim.events import Event

__all__ = [
    "plot_trajectories",
    "animate",
    "render_frame",
    "render_env",
    "frame_count",
]

_LEVEL_COLOURS = ("#d62728", "#1f77b4", "#2ca02c", "#ff7f0e", "#9467bd", "#8c564b", "#e377c2")
_OBSTACLE = "#7f7f7f"
_TARGET = "#bcbd22"


def _level_colour(level: int) -> str:
    return _LEVEL_COLOURS[int(level) % len(_LEVEL_COLOURS)]


def _np(x) -> np.ndarray:
    if isinstance(x, torch.Tensor):
        return x.detach().cpu().numpy()
    return np.asarray(x)


def _axes(fig: Figure, half: float, title: str | None):
    ax = fig.add_axes((0.13, 0.09, 0.84, 0.84)) if title else fig.add_axes((0.13, 0.09, 0.84, 0.88))
    ax.set_xlim(-half, half)
    ax.set_ylim(-half, half)
    ax.set_aspect("equal")
    ax.set_xlabel("x (m)")
    ax.set_ylabel("y (m)")
    ax.grid(True, lw=0.3, alpha=0.5)
    if title:
        ax.set_title(title, fontsize=9)
    return ax


def _draw_static(ax, obstacles: np.ndarray, target: np.ndarray, target_radius: float) -> None:
    discs = [Circle((float(x), float(y)), float(r)) for x, y, r in active_discs(obstacles)]
    ax.add_collection(PatchCollection(discs, facecolor=_OBSTACLE, edgecolor="k", lw=0.5, alpha=0.8))
    ax.add_patch(
        Circle(tuple(map(float, target)), target_radius, fc=_TARGET, ec="k", lw=0.6, alpha=0.6)
    )
    ax.plot(*map(float, target), marker="*", ms=10, color="k", ls="none")


def _links(position: np.ndarray, parent_index: np.ndarray) -> np.ndarray:
    """Segments from each follower to its parent, ``[N, 2, 2]``."""
    return np.stack((position[1:], position[parent_index]), axis=1)


def plot_trajectories(
    episode: Mapping,
    path: str | Path,
    instants: int | Sequence[int] = 4,
    dpi: int = 120,
    title: str | None = None,
) -> Path:
    """Writes a PNG of an episode from :func:`~formation.evaluation.rollout.record_episode`.

    Draws the obstacles (discs), the target (its reach radius and a star), every vehicle's path
    coloured by its tree level, and the formation at a few instants (lines from each follower to
    its parent, vehicles as dots), with a legend, an equal aspect and the map's bounds.

    Args:
        episode: the dict of :func:`~formation.evaluation.rollout.record_episode`.
        path: output file (``.png``).
        instants: how many evenly spaced instants to draw the formation at (the first and last
            included), or the explicit state indices.
        dpi: resolution (the figure is 6.4 x 6.4 in).
        title: default: the formation size, the final event and the duration.

    Returns:
        ``path``.
    """
    path = Path(path)
    pos = np.asarray(episode["positions"])  # [T+1, n, 2]
    levels = np.asarray(episode["levels"])
    parents = np.asarray(episode["parent_index"])
    steps = pos.shape[0]
    if isinstance(instants, int):
        idx = np.unique(np.linspace(0, steps - 1, max(int(instants), 1)).round().astype(int))
    else:
        idx = np.asarray([i % steps for i in instants], dtype=int)
    if title is None:
        title = (
            f"{pos.shape[1]} vehicles, {Event(int(episode['event'])).name.lower()} after "
            f"{float(episode['time'][-1]):.1f} s"
        )
    fig = Figure(figsize=(6.4, 6.4), dpi=dpi)
    FigureCanvasAgg(fig)
    ax = _axes(fig, float(episode["map_half_size"]), title)
    _draw_static(ax, episode["obstacles"], episode["target"], float(episode["target_radius"]))
    for lv in np.unique(levels):
        colour = _level_colour(lv)
        members = np.nonzero(levels == lv)[0]
        segs = [pos[:, j] for j in members]
        ax.add_collection(LineCollection(segs, colors=colour, lw=1.0 if lv else 1.6, alpha=0.9))
        label = "leader" if lv == 0 else f"level {lv} follower"
        ax.plot([], [], color=colour, lw=1.5, label=label)
    for k, i in enumerate(idx):
        shade = 0.35 + 0.65 * (k + 1) / len(idx)
        ax.add_collection(
            LineCollection(_links(pos[i], parents), colors="k", lw=0.7, alpha=shade, zorder=3)
        )
        ax.scatter(
            pos[i, :, 0],
            pos[i, :, 1],
            s=9,
            c=[_level_colour(v) for v in levels],
            edgecolors="k",
            linewidths=0.3,
            zorder=4,
        )
        ax.annotate(
            f"{float(episode['time'][i]):.0f} s",
            pos[i, 0],
            xytext=(4, 4),
            textcoords="offset points",
            fontsize=6,
        )
    ax.plot([], [], color="k", lw=0.7, label="formation links")
    ax.plot([], [], marker="o", color=_OBSTACLE, ls="none", label="obstacle")
    ax.plot([], [], marker="*", color="k", ls="none", label="target")
    ax.legend(loc="upper left", fontsize=7, framealpha=0.85)
    path.parent.mkdir(parents=True, exist_ok=True)
    fig.savefig(path, format="png")
    return path


class _Scene:
    """A reusable figure: the static part (axes, obstacles, target) is drawn once and restored
    from a cached background; only the moving artists are drawn per frame (blitting)."""

    def __init__(
        self,
        obstacles,
        target,
        *,
        levels: np.ndarray,
        parent_index: np.ndarray | None,
        map_half_size: float,
        target_radius: float,
        size: tuple[int, int],
        dpi: int,
        arrow: float,
    ) -> None:
        w, h = size
        self.fig = Figure(figsize=(w / dpi, h / dpi), dpi=dpi)
        self.canvas = FigureCanvasAgg(self.fig)
        self.ax = ax = _axes(self.fig, map_half_size, title=" ")
        _draw_static(ax, _np(obstacles), _np(target), target_radius)
        self.parents = parent_index
        self.arrow = arrow
        colours = [_level_colour(v) for v in levels]
        n = len(levels)
        self.trails = [
            ax.plot([], [], color=c, lw=0.8, alpha=0.7, animated=True)[0] for c in colours
        ]
        self.links = LineCollection([], colors="k", lw=0.6, zorder=3, animated=True)
        ax.add_collection(self.links)
        self.slots = ax.scatter([], [], s=14, marker="x", c="k", lw=0.6, zorder=3, animated=True)
        self.dots = ax.scatter(
            np.zeros(n),
            np.zeros(n),
            s=12,
            c=colours,
            edgecolors="k",
            linewidths=0.3,
            zorder=4,
            animated=True,
        )
        self.heads = LineCollection([], colors=colours, lw=1.2, zorder=5, animated=True)
        ax.add_collection(self.heads)
        self.title = ax.text(
            0.5,
            1.01,
            "",
            transform=ax.transAxes,
            ha="center",
            va="bottom",
            fontsize=8,
            animated=True,
        )
        self.canvas.draw()
        self.background = self.canvas.copy_from_bbox(self.fig.bbox)

    def frame(self, position, heading, *, slots=None, trail=None, title=None) -> np.ndarray:
        """The frame for one state: ``position`` ``[n, 2]`` m, ``heading`` ``[n]`` rad, optional
        ``slots`` ``[N, 2]`` m and ``trail`` ``[T, n, 2]`` m. Returns ``[H, W, 3]`` uint8."""
        position = np.asarray(position, dtype=np.float32)
        heading = np.asarray(heading, dtype=np.float32).reshape(-1)
        self.dots.set_offsets(position)
        tip = position + self.arrow * np.stack((np.cos(heading), np.sin(heading)), -1)
        self.heads.set_segments(np.stack((position, tip), axis=1))
        if self.parents is not None and len(self.parents):
            self.links.set_segments(_links(position, self.parents))
        self.slots.set_offsets(np.zeros((0, 2)) if slots is None else np.asarray(slots))
        for j, line in enumerate(self.trails):
            if trail is None:
                line.set_data([], [])
            else:
                line.set_data(trail[:, j, 0], trail[:, j, 1])
        self.title.set_text(title or "")
        self.canvas.restore_region(self.background)
        for artist in (*self.trails, self.links, self.slots, self.dots, self.heads, self.title):
            self.ax.draw_artist(artist)
        rgba = np.asarray(self.canvas.buffer_rgba())
        return np.array(rgba[..., :3])  # a copy: the buffer is reused by the next frame


def render_frame(
    position,
    heading,
    obstacles,
    target,
    *,
    slots=None,
    parent_index=None,
    levels=None,
    trail=None,
    map_half_size: float = 250.0,
    target_radius: float = 10.0,
    title: str | None = None,
    size: tuple[int, int] = (480, 480),
    dpi: int = 80,
) -> np.ndarray:
    """One RGB frame of one formation (env 0 when batched).

    Args:
        position: ``[n, 2]`` or ``[B, n, 2]`` vehicle positions (m, world frame, leader first).
        heading: ``[n]``, ``[n, 1]``, ``[B, n]`` or ``[B, n, 1]`` headings (rad).
        obstacles: ``[M, 3]`` or ``[B, M, 3]`` discs ``(x, y, r)`` (m); inactive padding is
            skipped.
        target: ``[2]`` (m).
        slots: optional ``[N, 2]`` / ``[B, N, 2]`` desired follower positions (drawn as x).
        parent_index: optional ``[N]`` parent of each follower (index into the ``n`` vehicles):
            draws the formation links.
        levels: optional ``[n]`` tree levels for the colours (default: the leader 0, the others 1).
        trail: optional ``[T, n, 2]`` past positions (m).
        map_half_size, target_radius: m.
        title: optional text above the map.
        size: ``(width, height)`` in pixels; dpi: text scale.

    Returns:
        ``[H, W, 3]`` uint8 RGB image (``H, W = size[1], size[0]``).
    """
    position = _np(position)
    batched = position.ndim == 3
    if batched:
        position = position[0]
    n = position.shape[0]
    heading = _np(heading).reshape(-1)
    if heading.size != n:  # batched: [B, n] or [B, n, 1]
        heading = heading.reshape(-1, n)[0]
    obstacles = _np(obstacles)
    if obstacles.ndim == 3:
        obstacles = obstacles[0]
    if slots is not None:
        slots = _np(slots)
        slots = slots[0] if slots.ndim == 3 else slots
    if levels is None:
        levels = np.ones(n, dtype=np.int64)
        levels[0] = 0
    scene = _Scene(
        obstacles,
        target,
        levels=np.asarray(_np(levels)),
        parent_index=None if parent_index is None else _np(parent_index).astype(int),
        map_half_size=map_half_size,
        target_radius=target_radius,
        size=size,
        dpi=dpi,
        arrow=0.03 * map_half_size,
    )
    return scene.frame(position, heading, slots=slots, trail=trail, title=title)


def render_env(env, index: int = 0, **kwargs) -> np.ndarray:
    """:func:`render_frame` of a :class:`~formation.sim.env.FormationEnv`'s current state (env
    ``index``): positions, headings, slots, formation links and obstacles read from the env.
    Extra keyword arguments go to :func:`render_frame`. Returns ``[H, W, 3]`` uint8."""
    levels = np.concatenate(([0], _np(env.formation.levels)))
    return render_frame(
        env.position[index],
        env.heading[index],
        env.obstacles[index],
        env.target,
        slots=env.formation_slots()[index],
        parent_index=env.parent_index,
        levels=levels,
        map_half_size=env.config.world.map_half_size,
        target_radius=env.config.world.target_radius,
        **kwargs,
    )


def animate(
    episode: Mapping,
    path: str | Path,
    fps: int = 10,
    stride: int = 2,
    size: tuple[int, int] = (400, 400),
    dpi: int = 72,
    trail: int | None = None,
) -> Path:
    """Writes a GIF of an episode from :func:`~formation.evaluation.rollout.record_episode`.

    One frame per ``stride`` states (the last state always included), so an episode of ``T``
    steps gives ``ceil((T+1) / stride)`` frames, or one more when the last state falls between
    two strides. Each frame shows the obstacles, the target, the vehicles with their headings,
    their paths so far (the last ``trail`` states, default all), the formation links and the
    slots. A 400-step paper-9 episode at the defaults is about 0.7 MB (one fixed palette for
    all frames keeps the frame-to-frame deltas small).

    Args:
        episode: the dict of :func:`~formation.evaluation.rollout.record_episode`.
        path: output file (``.gif``).
        fps: frames per second of the GIF.
        stride: states per frame (>= 1).
        size: ``(width, height)`` in pixels; dpi: text scale.
        trail: states of path history drawn behind each vehicle (``None``: the whole path).

    Returns:
        ``path``.
    """
    if stride < 1 or fps < 1:
        raise ValueError(f"stride and fps must be >= 1, got stride={stride}, fps={fps}")
    path = Path(path)
    pos = np.asarray(episode["positions"])
    heads = np.asarray(episode["headings"])
    slots = np.asarray(episode["slots"])
    times = np.asarray(episode["time"])
    events = np.asarray(episode["events"])
    steps = pos.shape[0]
    idx = list(range(0, steps, stride))
    if idx[-1] != steps - 1:
        idx.append(steps - 1)
    scene = _Scene(
        episode["obstacles"],
        episode["target"],
        levels=np.asarray(episode["levels"]),
        parent_index=np.asarray(episode["parent_index"]),
        map_half_size=float(episode["map_half_size"]),
        target_radius=float(episode["target_radius"]),
        size=size,
        dpi=dpi,
        arrow=0.03 * float(episode["map_half_size"]),
    )
    frames: list[Image.Image] = []
    palette: Image.Image | None = None
    for i in idx:
        lo = 0 if trail is None else max(0, i + 1 - trail)
        label = f"t = {float(times[i]):5.1f} s"
        if events[i]:
            label += f"  {Event(int(events[i])).name.lower()}"
        rgb = scene.frame(pos[i], heads[i], slots=slots[i], trail=pos[lo : i + 1], title=label)
        image = Image.fromarray(rgb)
        if palette is None:  # one palette for every frame: small frame-to-frame deltas
            palette = _palette(image)
        frames.append(image.quantize(palette=palette, dither=Image.Dither.NONE))
    path.parent.mkdir(parents=True, exist_ok=True)
    duration = max(int(round(1000 / fps)), 20)
    frames[0].save(
        path,
        format="GIF",
        save_all=True,
        append_images=frames[1:],
        duration=duration,
        loop=0,
        optimize=False,
    )
    return path


def _palette(first: Image.Image, colours: int = 96) -> Image.Image:
    """A fixed GIF palette: the first frame's colours plus pure and faded level colours (the
    paths are drawn later, so they are not all in the first frame)."""
    swatch = []
    for hexcode in (*_LEVEL_COLOURS, "#000000", "#ffffff", _OBSTACLE, _TARGET):
        rgb = np.array(to_rgb(hexcode))
        for fade in (0.0, 0.3, 0.6):
            swatch.append(np.round(255 * (rgb + (1 - rgb) * fade)).astype(np.uint8))
    strip = np.repeat(np.stack(swatch)[None], 64, axis=0)  # weight the swatch in the palette
    base = np.asarray(first.convert("RGB"))
    mix = np.concatenate((base.reshape(-1, 3), strip.reshape(-1, 3)))[None]
    return Image.fromarray(mix).quantize(colors=colours, method=Image.Quantize.MEDIANCUT)


def frame_count(steps: int, stride: int) -> int:
    """Frames :func:`animate` writes for an episode of ``steps`` states (``T+1``)."""
    return math.ceil(steps / stride) + (0 if (steps - 1) % stride == 0 else 1)
