"""Plans a scene with the hybrid planner and draws it.

    python -m experiments.plan --scenario crossing --out out/demo
    python -m experiments.plan --scene-file scene.json --frontend orca --backend min_snap

Writes ``trajectories.png`` (Fig. 8 style), ``profile.png`` (Fig. 9 style, one robot's position,
velocity, acceleration and jerk), ``animation.gif`` and ``plan.json`` (waypoints, coefficients,
metrics, solver status), and prints a summary table.
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import sys
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

import qp
from envs import scenarios

FRONTENDS = ("pretrained", "scripted", "orca")


def _frontend(name: str):
    from envs import EnvParams

    if name == "pretrained":
        from masac_jax.policy import load_pretrained

        return load_pretrained(), "MASAC (shipped policy)"
    if name == "scripted":
        from masac_jax.scripted import ScriptedPolicy

        return ScriptedPolicy(EnvParams()).act, "scripted goal seeking"
    if name == "orca":
        from masac_jax.orca import ORCAController

        return ORCAController(EnvParams()), "ORCA (perfect sensing)"
    path = Path(name)
    if path.is_dir():
        from masac_jax.policy import load_policy

        return load_policy(path), f"MASAC ({path.name})"
    raise SystemExit(
        f"--frontend must be one of {FRONTENDS} or a training run directory, got {name!r}"
    )


def _colors(n: int):
    import matplotlib.pyplot as plt

    return plt.cm.tab10(np.arange(n) % 10) if n <= 10 else plt.cm.tab20(np.arange(n) % 20)


def draw_trajectories(res, goals, h, path, title, boxes=False, half=(0.1, 0.1)):
    import matplotlib.pyplot as plt
    from matplotlib.patches import Rectangle

    wp = np.asarray(res.waypoints)
    t = np.arange(0.0, wp.shape[1] * res.dt - 1e-9 + res.dt / 5, res.dt / 5)
    smooth = np.asarray(res.sample(jnp.asarray(t)))
    fig, ax = plt.subplots(figsize=(6.2, 7.0))
    for i, c in enumerate(_colors(wp.shape[0])):
        ax.plot(wp[i, :, 0], wp[i, :, 1], "--", color=c, lw=1.0, alpha=0.8)
        ax.plot(smooth[i, :, 0], smooth[i, :, 1], "-", color=c, lw=2.0, label=f"robot {i}")
        ax.plot(*wp[i, 0], "s", color=c, ms=8, mec="k")
        ax.plot(*goals[i], "*", color=c, ms=15, mec="k")
        if boxes:
            for p in wp[i, ::2]:
                ax.add_patch(
                    Rectangle(
                        p - np.asarray(half),
                        2 * half[0],
                        2 * half[1],
                        fill=False,
                        lw=0.4,
                        color=c,
                        alpha=0.5,
                    )
                )
    ax.plot([], [], "k--", lw=1.0, label="front-end waypoints")
    ax.plot([], [], "k-", lw=2.0, label="smooth trajectory")
    ax.plot([], [], "ks", label="start")
    ax.plot([], [], "k*", ms=12, label="goal")
    ax.set(xlim=(-h, h), ylim=(-h, h), xlabel="x [m]", ylabel="y [m]", title=title)
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.1), fontsize=8, ncol=4)
    fig.tight_layout()
    fig.savefig(path, dpi=130)
    plt.close(fig)


def draw_profile(res, robot, path, title):
    import matplotlib.pyplot as plt

    wp = np.asarray(res.waypoints[robot])  # [T+1, 2]
    dt = res.dt
    tw = np.arange(wp.shape[0]) * dt
    t = np.linspace(0.0, tw[-1], 500)
    tj = jnp.asarray(t)
    fine = [np.asarray(res.trajectory.evaluate(tj, d)[robot]) for d in range(4)]
    v_w = np.diff(wp, axis=0) / dt
    a_w = np.diff(v_w, axis=0) / dt
    j_w = np.diff(a_w, axis=0) / dt
    coarse = [(tw, wp), (tw[:-1], v_w), (tw[1:-1], a_w), (tw[1:-2], j_w)]
    names = ["position [m]", "velocity [m/s]", "acceleration [m/s²]", "jerk [m/s³]"]
    fig, axes = plt.subplots(4, 1, figsize=(7, 8.5), sharex=True)
    for ax, name, (tc, yc), yf in zip(axes, names, coarse, fine, strict=True):
        for k, (axis, c) in enumerate((("x", "tab:blue"), ("y", "tab:red"))):
            style = "steps-post" if name.startswith(("acc", "jerk")) else "default"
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
    axes[0].set_title(title)
    axes[-1].set_xlabel("time [s]")
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)


def draw_animation(res, goals, h, radius, path, frames=60):
    import matplotlib.pyplot as plt
    from matplotlib.animation import FuncAnimation, PillowWriter
    from matplotlib.patches import Circle

    total = (res.waypoints.shape[-2] - 1) * res.dt
    t = np.linspace(0.0, total, frames)
    pos = np.asarray(res.sample(jnp.asarray(t)))  # [N, F, 2]
    fig, ax = plt.subplots(figsize=(4.6, 4.6))
    cols = _colors(pos.shape[0])
    ax.set(xlim=(-h, h), ylim=(-h, h), xlabel="x [m]", ylabel="y [m]")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    for i, c in enumerate(cols):
        ax.plot(pos[i, :, 0], pos[i, :, 1], "-", color=c, lw=0.8, alpha=0.4)
        ax.plot(*goals[i], "*", color=c, ms=12, mec="k")
    circles = [
        ax.add_patch(Circle(pos[i, 0], radius, color=c, alpha=0.55)) for i, c in enumerate(cols)
    ]
    label = ax.set_title("")

    def update(f):
        for i, circ in enumerate(circles):
            circ.center = tuple(pos[i, f])
        label.set_text(f"t = {t[f]:.1f} s  (safety circles, radius {radius:.2f} m)")
        return [*circles, label]

    anim = FuncAnimation(fig, update, frames=frames, blit=False)
    anim.save(path, writer=PillowWriter(fps=12))
    plt.close(fig)


def _load_scene(path: Path):
    data = json.loads(path.read_text())
    if not {"starts", "goals"} <= set(data):
        raise SystemExit(f"{path} must hold a JSON object with 'starts' and 'goals' lists")
    return np.asarray(data["starts"], np.float32), np.asarray(data["goals"], np.float32)


def _jsonable(status) -> dict:
    return {
        f.name: np.asarray(getattr(status, f.name)).tolist() for f in dataclasses.fields(status)
    }


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", default="crossing", help=f"one of {sorted(scenarios.SCENARIOS)}")
    ap.add_argument(
        "--scene-file",
        type=Path,
        default=None,
        help="JSON with 'starts' and 'goals' ([n_robots, 2] each)",
    )
    ap.add_argument("--robots", type=int, default=None, help="team size of a scaled scenario")
    ap.add_argument("--arena", type=float, default=None, help="arena half-size (m)")
    ap.add_argument(
        "--frontend", default="pretrained", help=f"one of {FRONTENDS} or a training run directory"
    )
    ap.add_argument("--backend", default="min_snap_corridor", help=f"one of {qp.METHODS}")
    ap.add_argument("--robot", type=int, default=0, help="robot of the profile figure")
    ap.add_argument("--boxes", action="store_true", help="draw the safety-zone boxes")
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--out", type=Path, default=Path("out/plan"))
    args = ap.parse_args(argv)

    import matplotlib

    matplotlib.use("Agg")
    from masac_jax.planner import HybridPlanner

    if args.backend not in qp.METHODS:
        raise SystemExit(f"--backend must be one of {qp.METHODS}, got {args.backend!r}")
    key = jax.random.PRNGKey(args.seed)
    if args.scene_file is not None:
        starts, goals = _load_scene(args.scene_file)
        name = args.scene_file.stem
        n, h = starts.shape[0], 1.0
    else:
        if args.scenario not in scenarios.SCENARIOS:
            raise SystemExit(
                f"unknown scenario {args.scenario!r}; valid: {sorted(scenarios.SCENARIOS)}"
            )
        n, h = scenarios.scenario_arena(args.scenario)
        fn = scenarios.get(args.scenario)
        if args.scenario == "random":
            n = args.robots or n
            starts, goals = fn(key, n, args.arena or h)
        elif args.robots is not None and args.scenario != "crossing":
            starts, goals = fn(key, num_robots=args.robots)
            n = args.robots
        else:
            starts, goals = fn(key)
        name = args.scenario
    h = args.arena or h
    frontend, fe_name = _frontend(args.frontend)
    planner = HybridPlanner(frontend, backend=args.backend, env={"arena_half_size": h})
    t0 = time.perf_counter()
    res = planner.plan(starts, goals, key)
    jax.block_until_ready(res)
    elapsed = time.perf_counter() - t0

    args.out.mkdir(parents=True, exist_ok=True)
    goals_np = np.asarray(goals)
    params = planner.env_params(n)
    title = f"{name}: {fe_name} + {args.backend}"
    files = {
        "trajectories": args.out / "trajectories.png",
        "profile": args.out / "profile.png",
        "animation": args.out / "animation.gif",
        "plan": args.out / "plan.json",
    }
    opts = qp.SmoothOptions(**planner.backend_options)
    draw_trajectories(
        res,
        goals_np,
        h,
        files["trajectories"],
        title,
        args.boxes,
        (opts.half_length, opts.half_width),
    )
    robot = min(max(args.robot, 0), n - 1)
    draw_profile(res, robot, files["profile"], f"robot {robot}: {title}")
    draw_animation(res, goals_np, h, params.safe_distance / 2, files["animation"])
    fm = {k: float(v) for k, v in res.frontend.items()}
    bm = {k: np.asarray(v).tolist() for k, v in res.backend.items()}
    plan = {
        "scenario": name,
        "frontend": fe_name,
        "backend": args.backend,
        "dt": res.dt,
        "starts": np.asarray(starts).tolist(),
        "goals": goals_np.tolist(),
        "waypoints": np.asarray(res.waypoints).tolist(),
        "coefficients": np.asarray(res.trajectory.coeffs).tolist(),
        "durations": np.asarray(res.trajectory.durations).tolist(),
        "frontend_metrics": fm,
        "backend_metrics": bm,
        "solver_status": _jsonable(res.status),
        "min_distance_waypoints": float(res.min_distance_waypoints),
        "min_distance_smooth": float(res.min_distance_smooth),
        "safe_distance": float(params.safe_distance),
        "plan_seconds_including_compile": elapsed,
    }
    files["plan"].write_text(json.dumps(plan, indent=1))

    print(f"\n{title}  ({n} robots, planned in {elapsed:.1f} s including compilation)")
    print(
        f"  front-end: success {fm['success']:.0f}, collisions {fm['collisions']:.0f}, "
        f"total distance {fm['total_distance']:.3f} m, total time {fm['total_time']:.0f} steps"
    )
    print(
        f"  {'robot':>5} {'comfort':>10} {'smooth':>9} {'energy':>9} {'length':>8} "
        f"{'converged':>9} {'violation':>9}"
    )
    for i in range(n):
        print(
            f"  {i:>5} {bm['cost_comfort'][i]:>10.3e} {bm['cost_smooth'][i]:>9.3f} "
            f"{bm['cost_energy'][i]:>9.3f} {bm['path_length'][i]:>8.3f} "
            f"{bool(res.status.converged[i])!s:>9} {float(res.status.max_violation[i]):>9.2e}"
        )
    print(
        f"  min pairwise distance: waypoints {plan['min_distance_waypoints']:.3f} m, smooth "
        f"{plan['min_distance_smooth']:.3f} m (safe distance {params.safe_distance} m)"
    )
    for k, v in files.items():
        print(f"  wrote {k:<12} {v}")
    return plan


if __name__ == "__main__":
    main(sys.argv[1:])
