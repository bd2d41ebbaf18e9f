"""The evaluation's figures: Fig. 6 (one scene per method, minimum distances) and Fig. 7 (the
larger scenes per method, total distance and average time), drawn from the results and the
rollouts of ``experiments.evaluation`` with ``masac_jax.plotting``'s panels and colours."""

from __future__ import annotations

from pathlib import Path
from typing import Any

import numpy as np

from experiments.paper import METHOD_NAMES, PAPER_FIG6_MIN_DISTANCE
from masac_jax.plotting import draw_episode, episode_legend, method_color, new_figure

__all__ = ["fig4", "fig6", "fig7"]


def _short(name: str) -> str:
    return METHOD_NAMES.get(name, name)


def _panel(ax, res: dict[str, Any], rollouts: dict, case_name: str, method: str) -> None:
    """Episode 0 of ``method`` on the case, titled with its label and numbers."""
    case = res["cases"][case_name]
    ex = case["methods"][method]["example"]
    ep = rollouts[(case_name, method)]
    n = case["num_robots"]
    status = "success" if ex["success"] else f"{ex['reached']}/{n} arrived"
    title = (
        f"{res['methods'][method]['label']}\nmin dist {ex['min_distance']:.3f} m at step "
        f"{ex['min_distance_step']}\n{status}, {ex['collisions']:.0f} collision pair-steps"
    )
    draw_episode(
        ax,
        ep.pos[0],
        ep.goals[0],
        case["arena_half_size"],
        safe_distance=res["settings"]["safe_distance"],
        goal_radius=res["settings"]["goal_radius"],
        first_reach=np.asarray(ex["first_reach_step"]),
        closest_step=ex["min_distance_step"],
        title=title,
    )


def fig6(res: dict[str, Any], rollouts: dict, path: str | Path) -> None:
    """The Fig. 6 scene for each method side by side, and a bar chart of the minimum pairwise
    distances against the paper's."""
    name = res["sections"]["fig6"]
    case = res["cases"][name]
    safe = res["settings"]["safe_distance"]
    methods = list(case["methods"])
    fig = new_figure((4.3 * (len(methods) + 1), 5.4))
    axes = fig.subplots(1, len(methods) + 1)
    for ax, method in zip(axes, methods, strict=False):
        _panel(ax, res, rollouts, name, method)
    fig.legend(handles=episode_legend(safe), loc="lower center", ncol=5, fontsize=8)
    ax = axes[-1]
    vals = [case["methods"][m]["example"]["min_distance"] for m in methods]
    x = np.arange(len(methods))
    bars = ax.bar(x, vals, color=[method_color(m) for m in methods], label="this reproduction")
    ax.bar_label(bars, fmt="%.3f", fontsize=8)
    paper = [PAPER_FIG6_MIN_DISTANCE.get("orca" if m.startswith("orca") else m) for m in methods]
    if case["scene_set"] == "crossing":
        px = [xi for xi, p in zip(x, paper, strict=True) if p is not None]
        ax.plot(px, [p for p in paper if p is not None], "kx", ms=9, mew=2, label="paper (Fig. 6)")
    ax.axhline(safe, color="r", ls="--", lw=1.2, label=f"safe_distance {safe} m")
    ax.set_xticks(x, [_short(m) for m in methods])
    ax.set(
        ylabel="minimum pairwise distance [m]",
        title=f"Minimum distance, {case['scene_set']} scene",
        ylim=(0, max(vals + [safe]) * 1.35),
    )
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3, axis="y")
    fig.suptitle(
        f"Fig. 6 style: the {case['num_robots']}-robot {case['scene_set']} scene "
        f"({case['episode_length']} steps)",
        fontsize=11,
    )
    fig.tight_layout(rect=(0, 0.07, 1, 0.97))
    fig.savefig(path, dpi=110)


def fig7(res: dict[str, Any], rollouts: dict, path: str | Path) -> None:
    """Each fixed scene per method, with bar charts of total distance and average time (hatched:
    not every robot arrived)."""
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    names = res["sections"]["fig7"]
    safe = res["settings"]["safe_distance"]
    methods = list(res["cases"][names[0]]["methods"])
    cols = len(methods) + 2
    fig = new_figure((3.9 * cols, 5.0 * len(names)))
    axes = fig.subplots(len(names), cols, squeeze=False)
    for row, name in zip(axes, names, strict=True):
        case = res["cases"][name]
        for ax, method in zip(row, methods, strict=False):
            _panel(ax, res, rollouts, name, method)
            head = f"{case['scene_set']} ({case['num_robots']} robots)\n"
            ax.set_title(head + ax.get_title(), fontsize=8)
        x = np.arange(len(methods))
        for ax, key, ylabel in (
            (row[-2], "total_distance", "total distance [m]"),
            (row[-1], "average_time", "average time [steps]"),
        ):
            vals = [case["methods"][m][key] for m in methods]
            bars = ax.bar(x, vals, color=[method_color(m) for m in methods])
            for b, m in zip(bars, methods, strict=True):
                if case["methods"][m]["success"] < 1:
                    b.set_hatch("//")
            ax.bar_label(bars, fmt="%.2f", fontsize=8)
            ax.set_xticks(x, [_short(m) for m in methods])
            ax.set(
                ylabel=ylabel,
                title=f"{case['scene_set']}: {ylabel.split(' [')[0]}",
                ylim=(0, max(vals) * 1.25 if max(vals) > 0 else 1),
            )
            ax.grid(alpha=0.3, axis="y")
        row[-1].axhline(case["episode_length"], color="gray", ls=":", lw=1)
    extra = [
        Patch(facecolor="w", edgecolor="k", hatch="//", label="bar: not every robot arrived"),
        Line2D([], [], color="gray", ls=":", label="episode length (steps)"),
    ]
    fig.legend(handles=episode_legend(safe) + extra, loc="lower center", ncol=7, fontsize=8)
    fig.suptitle("Fig. 7 style: the methods on the larger scenes", fontsize=11)
    fig.tight_layout(rect=(0, 0.045, 1, 0.98))
    fig.savefig(path, dpi=100)


def fig4(res: dict[str, Any], path: str | Path) -> None:
    """The learning curves of every run (the paper's Fig. 4 style): validation success against
    world-steps, the mean over seeds and its spread (± one std, shaded), thin lines per seed."""
    fig = new_figure((7.5, 4.5))
    ax = fig.subplots()
    for c in res["learning_curves"]:
        x = np.asarray(c["env_steps"]) / 1000
        mean, std = 100 * np.asarray(c["mean"]), 100 * np.asarray(c["std"])
        color = method_color(c["algorithm"])
        per_seed = 100 * np.asarray(c["per_seed"])
        ax.plot(x, per_seed, color=color, lw=0.6, alpha=0.35)
        ax.plot(x, mean, color=color, lw=2, label=f"{c['label']} ({per_seed.shape[1]} seeds)")
        ax.fill_between(x, mean - std, mean + std, color=color, alpha=0.2)
    ax.set(
        xlabel="world-steps per seed [thousands]",
        ylabel="validation success [%]",
        ylim=(0, 100),
        title="Fig. 4 style: success on validation scenes during training (mean ± std over seeds)",
    )
    ax.title.set_fontsize(9)
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8, loc="lower right")
    fig.tight_layout()
    fig.savefig(path, dpi=100)
