"""Rolls out a decentralized policy in a scenario and draws the team's paths.

    python -m experiments.demo --out out/demo [--scenario crossing]

Writes ``trajectories.png`` and ``episode.json`` (the Table III metrics of the episode).
"""

from __future__ import annotations

import argparse
import json
from pathlib import Path

import jax
import numpy as np

from envs import EnvParams, scenarios
from masac_jax.evaluate import episode_metrics, rollout
from masac_jax.scripted import ScriptedPolicy


def draw_paths(pos: np.ndarray, goals: np.ndarray, params: EnvParams, path: Path, title: str):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.patches import Circle

    fig, ax = plt.subplots(figsize=(5.5, 5.5))
    colors = plt.cm.tab10(np.arange(pos.shape[1]) % 10)
    for i, c in enumerate(colors):
        ax.plot(pos[:, i, 0], pos[:, i, 1], "-o", ms=2.5, color=c, lw=1.2, label=f"robot {i}")
        ax.plot(*pos[0, i], "s", color=c, ms=8)
        ax.plot(*goals[i], "*", color=c, ms=14, mec="k")
        ax.add_patch(Circle(goals[i], params.goal_radius, fill=False, ls=":", color=c))
    h = params.arena_half_size
    ax.set(xlim=(-h, h), ylim=(-h, h), xlabel="x [m]", ylabel="y [m]", title=title)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper left", fontsize=8, title="square: start, star: goal", title_fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--out", type=Path, default=Path("out/demo"))
    ap.add_argument("--scenario", default="crossing", choices=sorted(scenarios.SCENARIOS))
    args = ap.parse_args(argv)
    n, h = scenarios.scenario_arena(args.scenario)
    params = EnvParams(num_robots=n, arena_half_size=h)
    starts, goals = scenarios.get(args.scenario)(jax.random.PRNGKey(0))
    policy = ScriptedPolicy(params)
    r = jax.jit(lambda s, g: rollout(lambda k, o, st: policy.act(o), s, g, params,
                                     jax.random.PRNGKey(0)))(starts, goals)
    metrics = {k: float(v) for k, v in episode_metrics(r).items()}
    args.out.mkdir(parents=True, exist_ok=True)
    png = args.out / "trajectories.png"
    draw_paths(np.asarray(r.pos), np.asarray(goals), params, png,
               f"{args.scenario}: scripted goal-seeking policy")
    (args.out / "episode.json").write_text(json.dumps(
        {"scenario": args.scenario, "policy": "scripted", "metrics": metrics,
         "waypoints": np.asarray(r.pos).transpose(1, 0, 2).tolist()}, indent=2))
    for k, v in metrics.items():
        print(f"{k:>18}: {v:.3f}")
    print(f"wrote {png} and {args.out / 'episode.json'}")
    return metrics


if __name__ == "__main__":
    main()
