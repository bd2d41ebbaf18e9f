"""Figures of plans and episodes, with one set of colours.

- :func:`plot_plan`: waypoints dashed, smooth trajectories solid, starts and goals (Fig. 8 of the
  paper), optionally the safety-zone boxes;
- :func:`plot_backends`: one scene smoothed by several back-ends side by side, each with its
  continuous-time closest approach (:func:`closest_approach`) marked;
- :func:`plot_profile`: one robot's position, velocity, acceleration and jerk over time, front-end
  against smooth (Fig. 9);
- :func:`animate_plan`: the team moving along the smooth trajectories, with safety circles;
- :func:`draw_episode` and :func:`episode_legend`: one panel of an episode's paths (the panels of
  Fig. 6 and Fig. 7).

Every function takes a ``PlanResult`` (one scene, or a batch and ``scene=``) or plain arrays, draws
on figures of its own (no global pyplot state) and saves them when given a path.
"""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "METHOD_COLORS",
    "animate_plan",
    "closest_approach",
    "draw_episode",
    "episode_legend",
    "method_color",
    "new_figure",
    "plot_backends",
    "plot_plan",
    "plot_profile",
    "robot_colors",
]

METHOD_COLORS = {
    "masac": "tab:orange",
    "orca": "tab:blue",
    "orca_tuned": "tab:cyan",
    "scripted": "tab:green",
    "maddpg": "tab:purple",
    "matd3": "tab:brown",
    "maac": "tab:pink",
}
"""One colour per method of the evaluation."""


def method_color(name: str) -> str:
    """The colour of a method (grey for one without its own)."""
    return METHOD_COLORS.get(name, "tab:gray")


def robot_colors(n: int) -> np.ndarray:
    """``[n, 4]`` RGBA colours, one per robot (tab10, tab20 beyond ten robots)."""
    import matplotlib

    cmap = matplotlib.colormaps["tab10" if n <= 10 else "tab20"]
    return cmap(np.arange(n) % cmap.N)


def new_figure(figsize: tuple[float, float]):
    """A matplotlib ``Figure`` with its own Agg canvas (no pyplot, no global backend)."""
    from matplotlib.backends.backend_agg import FigureCanvasAgg
    from matplotlib.figure import Figure

    fig = Figure(figsize=figsize)
    FigureCanvasAgg(fig)
    return fig


def _scene(result: Any, scene: int | None) -> Any:
    """One scene of a ``PlanResult`` (``scene`` indexes a batch; default 0), as NumPy."""
    import jax

    r = result.to_numpy()
    if r.waypoints.ndim == 4:
        b = 0 if scene is None else scene
        if not 0 <= b < r.waypoints.shape[0]:
            raise ValueError(f"scene must be in [0, {r.waypoints.shape[0]}), got {scene}")
        return jax.tree.map(lambda x: x[b], r)
    if scene not in (None, 0):
        raise ValueError(f"the result holds one scene; scene must be None or 0, got {scene}")
    return r


def _save(fig, path: str | Path | None, dpi: int) -> None:
    if path is not None:
        fig.savefig(path, dpi=dpi)


def _arena(ax, h: float) -> None:
    ax.set(xlim=(-h, h), ylim=(-h, h), xlabel="x [m]", ylabel="y [m]")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)


def _draw_plan(ax, r: Any, boxes: tuple[float, float] | None = None, legend: bool = True) -> None:
    """One scene's waypoints (dashed), smooth trajectories (solid), starts and goals on ``ax``."""
    from matplotlib.patches import Rectangle

    wp = r.waypoints  # [N, T+1, 2]
    t = np.arange(0.0, float(np.max(r.duration)) + 1e-9, r.dt / 5)
    smooth = np.asarray(r.sample(t))
    for i, c in enumerate(robot_colors(wp.shape[0])):
        ax.plot(wp[i, :, 0], wp[i, :, 1], "--", color=c, lw=1.0, alpha=0.8)
        ax.plot(smooth[i, :, 0], smooth[i, :, 1], "-", color=c, lw=2.0, label=f"robot {i}")
        ax.plot(*wp[i, 0], "s", color=c, ms=8, mec="k")
        ax.plot(*r.goals[i], "*", color=c, ms=15, mec="k")
        if boxes is not None:
            hl, hw = boxes
            for p in wp[i, ::2]:
                ax.add_patch(
                    Rectangle(
                        (p[0] - hl, p[1] - hw),
                        2 * hl,
                        2 * hw,
                        fill=False,
                        lw=0.4,
                        color=c,
                        alpha=0.5,
                    )
                )
    if legend:
        ax.plot([], [], "k--", lw=1.0, label="front-end waypoints")
        ax.plot([], [], "k-", lw=2.0, label="smooth trajectory")
        ax.plot([], [], "ks", label="start")
        ax.plot([], [], "k*", ms=12, label="goal")
    _arena(ax, r.arena_half_size)


def plot_plan(
    result: Any,
    path: str | Path | None = None,
    *,
    scene: int | None = None,
    title: str | None = None,
    boxes: tuple[float, float] | None = None,
):
    """Waypoints and smooth trajectories of every robot, with starts and goals (Fig. 8 style).

    ``boxes``: ``(half_length, half_width)`` of the safety-zone boxes to draw around every second
    waypoint. Returns the matplotlib ``Figure`` (saved to ``path`` if given).
    """
    r = _scene(result, scene)
    fig = new_figure((6.2, 7.0))
    ax = fig.subplots()
    _draw_plan(ax, r, boxes)
    ax.set_title(title or f"{r.waypoints.shape[0]} robots, back-end {r.trajectory.method}")
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), fontsize=8, ncol=4)
    fig.tight_layout()
    _save(fig, path, 130)
    return fig


def closest_approach(result: Any, interval: float = 0.01) -> tuple[float, float, int, int]:
    """``(distance, time, i, j)``: the smallest centre distance of one scene's smooth
    trajectories, sampled every ``interval`` s, when it happens and between which robots."""
    r = result
    t = np.arange(0.0, float(np.max(r.duration)) + 1e-9, interval)
    pos = np.asarray(r.sample(t))  # [N, T, 2]
    n = pos.shape[0]
    d = np.linalg.norm(pos[:, None] - pos[None], axis=-1)  # [N, N, T]
    d[np.arange(n), np.arange(n)] = np.inf
    i, j, k = np.unravel_index(np.argmin(d), d.shape)
    return float(d[i, j, k]), float(t[k]), int(i), int(j)


def plot_backends(
    results: dict[str, Any],
    path: str | Path | None = None,
    *,
    scene: int | None = None,
    safe_distance: float | None = None,
):
    """The same scene smoothed by several back-ends, one panel each (``{title: PlanResult}``),
    each with its closest approach in continuous time (every 0.01 s) marked: the two robots'
    safety discs of diameter ``safe_distance`` at that instant (default: the plan's world's)
    and the distance. Returns the ``Figure`` (saved to ``path`` if given)."""
    from matplotlib.patches import Circle

    fig = new_figure((5.2 * len(results), 6.0))
    axes = np.atleast_1d(fig.subplots(1, len(results)))
    for ax, (title, result) in zip(axes, results.items(), strict=True):
        r = _scene(result, scene)
        _draw_plan(ax, r, legend=ax is axes[0])
        dist, t, i, j = closest_approach(r)
        safe = safe_distance if safe_distance is not None else float(r.safe_distance)
        at = np.asarray(r.sample(np.array([t])))[:, 0]
        ok = dist >= safe - 1e-9
        for k in (i, j):
            ax.add_patch(
                Circle(at[k], safe / 2, fill=False, lw=1.5, color="g" if ok else "r", ls="-")
            )
        ax.plot(*zip(at[i], at[j], strict=True), color="g" if ok else "r", lw=1.5)
        ax.set_title(
            f"{title}\nclosest approach {dist:.3f} m at t = {t:.2f} s "
            f"({'keeps' if ok else 'breaks'} {safe:g} m)",
            fontsize=9,
        )
    axes[0].legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), fontsize=8, ncol=4)
    fig.tight_layout()
    _save(fig, path, 110)
    return fig


def plot_profile(
    result: Any,
    robot: int = 0,
    path: str | Path | None = None,
    *,
    scene: int | None = None,
    title: str | None = None,
):
    """Position, velocity, acceleration and jerk of ``robot`` over time: finite differences of
    the waypoints dashed, the smooth trajectory solid (Fig. 9 style). Returns the ``Figure``."""
    r = _scene(result, scene)
    n = r.waypoints.shape[0]
    if not 0 <= robot < n:
        raise ValueError(f"robot must be in [0, {n}), got {robot}")
    wp = r.waypoints[robot]  # [T+1, 2]
    dt = r.dt * float(r.time_scale)  # the plan's time per waypoint
    tw = np.arange(wp.shape[0]) * dt
    t = np.linspace(0.0, tw[-1], 500)
    fine = [np.asarray(r.trajectory.evaluate(t, d)[robot]) for d in range(4)]
    v_w = np.diff(wp, axis=0) / dt
    a_w = np.diff(v_w, axis=0) / dt
    j_w = np.diff(a_w, axis=0) / dt
    coarse = [(tw, wp), (tw[:-1], v_w), (tw[1:-1], a_w), (tw[1:-2], j_w)]
    names = ["position [m]", "velocity [m/s]", "acceleration [m/s²]", "jerk [m/s³]"]
    fig = new_figure((7, 8.5))
    axes = fig.subplots(4, 1, sharex=True)
    for ax, name, (tc, yc), yf in zip(axes, names, coarse, fine, strict=True):
        style = "steps-post" if name.startswith(("acc", "jerk")) else "default"
        for k, (axis, c) in enumerate((("x", "tab:blue"), ("y", "tab:red"))):
            ax.plot(
                tc,
                yc[:, k],
                "--",
                color=c,
                lw=1.0,
                drawstyle=style,
                label=f"{axis}: waypoint finite differences",
            )
            ax.plot(t, yf[:, k], "-", color=c, lw=1.8, label=f"{axis}: smooth trajectory")
        ax.set_ylabel(name)
        ax.grid(alpha=0.3)
    axes[0].legend(fontsize=7, ncol=2)
    axes[0].set_title(title or f"robot {robot}")
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    _save(fig, path, 120)
    return fig


def animate_plan(
    result: Any, path: str | Path, *, scene: int | None = None, frames: int = 60, fps: int = 12
) -> Path:
    """A GIF of the team moving along the smooth trajectories, each robot a circle of radius
    ``safe_distance / 2`` (two circles overlap exactly when the robots collide)."""
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Circle

    r = _scene(result, scene)
    t = np.linspace(0.0, float(np.max(r.duration)), frames)
    pos = np.asarray(r.sample(t))  # [N, F, 2]
    radius = r.safe_distance / 2
    fig = new_figure((4.6, 4.6))
    ax = fig.subplots()
    _arena(ax, r.arena_half_size)
    cols = robot_colors(pos.shape[0])
    for i, c in enumerate(cols):
        ax.plot(pos[i, :, 0], pos[i, :, 1], "-", color=c, lw=0.8, alpha=0.4)
        ax.plot(*r.goals[i], "*", color=c, ms=12, mec="k")
    circles = [
        ax.add_patch(Circle(pos[i, 0], radius, color=c, alpha=0.55)) for i, c in enumerate(cols)
    ]
    label = ax.set_title("")

    def update(f):
        for i, circ in enumerate(circles):
            circ.center = tuple(pos[i, f])
        label.set_text(f"t = {t[f]:.1f} s  (safety circles, radius {radius:.2f} m)")
        return [*circles, label]

    FuncAnimation(fig, update, frames=frames, blit=False).save(path, writer=PillowWriter(fps=fps))
    return Path(path)


def draw_episode(
    ax: Any,
    pos: np.ndarray,
    goals: np.ndarray,
    arena_half_size: float,
    *,
    safe_distance: float,
    goal_radius: float,
    first_reach: np.ndarray | None = None,
    closest_step: int | None = None,
    title: str | None = None,
) -> None:
    """One episode's paths on ``ax``: ``pos [T+1, N, 2]`` up to each robot's first arrival
    (``first_reach [N]``, default the whole episode), dots every 5 steps, hollow starts, goals
    with their goal radius, the robots' discs at ``closest_step`` and the arena walls."""
    from matplotlib.patches import Circle, Rectangle

    h = arena_half_size
    steps = pos.shape[0] - 1
    first = np.full(pos.shape[1], steps) if first_reach is None else np.asarray(first_reach)
    for i, c in enumerate(robot_colors(pos.shape[1])):
        end = min(int(first[i]), steps)
        ax.plot(pos[: end + 1, i, 0], pos[: end + 1, i, 1], "-", color=c, lw=1.6)
        ax.plot(pos[: end + 1 : 5, i, 0], pos[: end + 1 : 5, i, 1], ".", color=c, ms=4)
        ax.plot(*goals[i], "*", color=c, ms=13, mec="k", mew=0.6)
        ax.plot(*pos[0, i], "s", mfc="none", mec=c, ms=9, mew=1.8)  # hollow: goals may coincide
        ax.add_patch(Circle(goals[i], goal_radius, fill=False, ls=":", color=c, lw=0.8))
        if closest_step is not None:
            ax.add_patch(Circle(pos[closest_step, i], safe_distance / 2, color=c, alpha=0.25, lw=0))
    ax.add_patch(Rectangle((-h, -h), 2 * h, 2 * h, fill=False, color="0.4", lw=1.0))
    ax.set(xlim=(-h - 0.05, h + 0.05), ylim=(-h - 0.05, h + 0.05), xlabel="x [m]", ylabel="y [m]")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    if title:
        ax.set_title(title, fontsize=9)


def episode_legend(safe_distance: float) -> list[Any]:
    """Legend handles of :func:`draw_episode`'s marks."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [
        Line2D([], [], color="k", lw=1.6, marker=".", ms=4, label="path (dots every 5 steps)"),
        Line2D([], [], color="k", ls="", marker="s", mfc="none", ms=8, mew=1.5, label="start"),
        Line2D([], [], color="k", ls="", marker="*", ms=12, label="goal (dotted: goal radius)"),
        Patch(color="k", alpha=0.25, label=f"robot discs (diameter {safe_distance} m), closest"),
        Patch(fill=False, edgecolor="0.4", label="arena walls"),
    ]
