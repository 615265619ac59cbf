"""Figures of a data set: the paper's Fig. 2 (one episode: every agent's path, start,
goal and end), Fig. 3 (all episodes overlaid) and an animated GIF of an episode.

Matplotlib with the Agg backend; every file is written to a temporary name and renamed.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
from matplotlib.animation import FuncAnimation, PillowWriter  # noqa: E402
from matplotlib.patches import Circle  # noqa: E402

from madg.data.dataset import Dataset  # noqa: E402
from madg.data.stats import dataset_radius, pairwise_min_distance  # noqa: E402
from madg.errors import DataError  # noqa: E402
from madg.plotting._save import save_figure, write_atomically  # noqa: E402

EPISODE_FIGURE = "fig2_episode_{index}.png"
ALL_FIGURE = "fig3_all_episodes.png"
ANIMATION = "episode_{index}.gif"


def _color(i: int) -> Any:
    return plt.get_cmap("tab10")(i % 10)


def _check_index(ds: Dataset, index: int) -> None:
    if not 0 <= index < ds.num_episodes:
        raise DataError(f"episode {index} out of range: the data set has {ds.num_episodes}")


def _label(ds: Dataset, index: int) -> str:
    e = index if ds.episode_index is None else int(ds.episode_index[index])
    return f"episode {e}"


def _limits(ax: Any, xy: Any, pad: float = 0.5) -> None:
    lo, hi = xy.min(0), xy.max(0)
    ax.set_xlim(float(lo[0]) - pad, float(hi[0]) + pad)
    ax.set_ylim(float(lo[1]) - pad, float(hi[1]) + pad)


def plot_episode(ds: Dataset, index: int, path: Path) -> Path:
    """Fig. 2: one episode, each agent's path with its start (circle), goal (star, when
    known) and end (square), and the agents' discs at their closest approach."""
    _check_index(ds, index)
    pos = ds.states[index, :, :, :2].numpy()  # (T+1, N, 2)
    goal = ds.params.get("goal")
    r = dataset_radius(ds)
    fig, ax = plt.subplots(figsize=(6, 6))
    d = (pos[:, :, None] - pos[:, None]).__pow__(2).sum(-1) ** 0.5
    for i in range(d.shape[1]):
        d[:, i, i] = float("inf")
    t_close = int(d.min(axis=(1, 2)).argmin()) if ds.num_agents > 1 else 0
    for i in range(ds.num_agents):
        c = _color(i)
        ax.plot(pos[:, i, 0], pos[:, i, 1], "-", color=c, lw=2, label=f"agent {i + 1}")
        ax.plot(*pos[0, i], "o", color=c, ms=9, mec="k")
        ax.plot(*pos[-1, i], "s", color=c, ms=8, mec="k")
        if goal is not None and goal.shape[-1] == 2:
            ax.plot(*goal[index, i].numpy(), "*", color=c, ms=16, mec="k")
        ax.add_patch(Circle(tuple(pos[t_close, i]), r, fc=c, ec="k", alpha=0.35))
    # Marker legend entries in neutral colors (the agents' colors are in their lines).
    for marker, ms, name in (("o", 9, "start"), ("s", 8, "end"), ("*", 14, "goal")):
        if name != "goal" or (goal is not None and goal.shape[-1] == 2):
            ax.plot([], [], marker, color="w", mec="k", ms=ms, label=name)
    if ds.num_agents > 1:
        dmin = float(pairwise_min_distance(ds.states[index : index + 1, :, :, :2])[0])
        ax.set_title(f"{ds.scenario}: {_label(ds, index)} (closest approach {dmin:.2f} m "
                     f"at t = {t_close * ds.dt:.1f} s, discs)")
    else:
        ax.set_title(f"{ds.scenario}: {_label(ds, index)}")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    ax.legend(loc="best", fontsize=8)
    return save_figure(fig, path)


def plot_all(ds: Dataset, path: Path, max_episodes: int | None = None) -> Path:
    """Fig. 3: all episodes (or the first ``max_episodes``) overlaid, one color per agent,
    starts as dots and ends as crosses."""
    E = ds.num_episodes if max_episodes is None else min(ds.num_episodes, max_episodes)
    pos = ds.states[:E, :, :, :2].numpy()
    fig, ax = plt.subplots(figsize=(7, 7))
    alpha = max(0.03, min(0.8, 3.0 / max(E, 1) ** 0.5))
    for i in range(ds.num_agents):
        c = _color(i)
        for e in range(E):
            ax.plot(pos[e, :, i, 0], pos[e, :, i, 1], "-", color=c, lw=0.7, alpha=alpha,
                    label=f"agent {i + 1}" if e == 0 else None)
        ax.plot(pos[:, 0, i, 0], pos[:, 0, i, 1], ".", color=c, ms=3, alpha=0.6)
        ax.plot(pos[:, -1, i, 0], pos[:, -1, i, 1], "x", color=c, ms=3, alpha=0.6)
    ax.set_title(f"{E} simulated trajectories ({ds.scenario}, {ds.num_agents} agents)")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_aspect("equal", adjustable="datalim")
    ax.grid(True, alpha=0.3)
    leg = ax.legend(loc="best", fontsize=8)
    for h in leg.legend_handles:
        if h is not None:
            h.set_alpha(1.0)
    return save_figure(fig, path)


def animate_episode(ds: Dataset, index: int, path: Path, fps: int | None = None) -> Path:
    """An animated GIF of one episode: the agents as discs of their radius with trails,
    their goals as stars (default frame rate: real time, 1 / dt)."""
    _check_index(ds, index)
    pos = ds.states[index, :, :, :2].numpy()
    goal = ds.params.get("goal")
    r = dataset_radius(ds)
    fig, ax = plt.subplots(figsize=(5, 5))
    xy = pos.reshape(-1, 2)
    if goal is not None and goal.shape[-1] == 2:
        import numpy as np

        xy = np.concatenate([xy, goal[index].numpy()])
        for i in range(ds.num_agents):
            ax.plot(*goal[index, i].numpy(), "*", color=_color(i), ms=14, mec="k")
    _limits(ax, xy, pad=0.5 + r)
    ax.set_aspect("equal")
    ax.grid(True, alpha=0.3)
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    trails = [ax.plot([], [], "-", color=_color(i), lw=1.5)[0] for i in range(ds.num_agents)]
    discs = [Circle(tuple(pos[0, i]), r, fc=_color(i), ec="k", alpha=0.8)
             for i in range(ds.num_agents)]
    for disc in discs:
        ax.add_patch(disc)
    title = ax.set_title("")

    def frame(t: int) -> list[Any]:
        for i in range(ds.num_agents):
            trails[i].set_data(pos[: t + 1, i, 0], pos[: t + 1, i, 1])
            discs[i].center = tuple(pos[t, i])
        title.set_text(f"{ds.scenario}: {_label(ds, index)}, t = {t * ds.dt:.1f} s")
        return [*trails, *discs, title]

    anim = FuncAnimation(fig, frame, frames=pos.shape[0], blit=False)
    writer = PillowWriter(fps=fps or max(1, round(1 / ds.dt)))
    return write_atomically(fig, path, lambda tmp: anim.save(str(tmp), writer=writer, dpi=80))


def plot_dataset(ds: Dataset, out_dir: Path, episode: int = 0, gif: bool = True,
                 max_episodes: int | None = None) -> list[Path]:
    """Fig. 2 of ``episode``, Fig. 3 of all episodes and (with ``gif``) the animation, in
    ``out_dir`` (created if missing); returns the files written."""
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    out = [
        plot_episode(ds, episode, out_dir / EPISODE_FIGURE.format(index=episode)),
        plot_all(ds, out_dir / ALL_FIGURE, max_episodes),
    ]
    if gif:
        out.append(animate_episode(ds, episode, out_dir / ANIMATION.format(index=episode)))
    return out
