"""Plans a scene with the hybrid planner and draws it.

    python -m experiments.plan --scenario crossing --out out/demo
    python -m experiments.plan --scene-file scene.json --frontend orca --backend min_snap

Writes ``trajectories.png`` (Fig. 8 style), ``profile.png`` (Fig. 9 style, one robot's position,
velocity, acceleration and jerk), ``animation.gif`` and ``plan.json`` (``PlanResult.save``:
waypoints, coefficients, arrival, metrics, solver status; ``PlanResult.load`` reads it back), and
prints a summary table.
"""

from __future__ import annotations

import json
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

from experiments._cli import add_solver, command, parser, retime_option, solver_options

__all__ = ["cli", "main"]

FILES = {
    "trajectories": "trajectories.png",
    "profile": "profile.png",
    "animation": "animation.gif",
    "plan": "plan.json",
}
"""What ``--out`` receives."""


def _load_scene(path: Path) -> tuple[np.ndarray, np.ndarray]:
    try:
        data = json.loads(path.read_text())
    except json.JSONDecodeError as err:
        raise ValueError(f"--scene-file {path}: invalid JSON ({err})") from None
    if not isinstance(data, dict) or not {"starts", "goals"} <= set(data):
        raise ValueError(f"--scene-file {path} must hold a JSON object with 'starts' and 'goals'")
    return np.asarray(data["starts"], np.float32), np.asarray(data["goals"], np.float32)


def _scene(args) -> tuple[str, np.ndarray, np.ndarray, float]:
    """``(name, starts, goals, arena_half_size)`` from ``--scene-file`` or ``--scenario``."""
    import jax

    from envs import scenarios
    from experiments.cases import draw_scene

    if args.scene_file is not None:
        starts, goals = _load_scene(args.scene_file)
        return args.scene_file.stem, starts, goals, args.arena or 1.0
    n, h = scenarios.scenario_arena(args.scenario)  # an unknown name lists the valid ones
    n = args.robots or n
    h = args.arena or h
    starts, goals = draw_scene(args.scenario, jax.random.PRNGKey(args.seed), n, h)
    return args.scenario, np.asarray(starts), np.asarray(goals), h


def _summary(title: str, res: Any, elapsed: float, files: dict[str, Path]) -> str:
    from qp import Reason

    fm = {k: float(v) for k, v in res.frontend.items()}
    bm = res.backend
    n = res.waypoints.shape[0]
    st = res.status
    lines = [
        f"\n{title}  ({n} robots, planned in {elapsed:.1f} s including compilation)",
        f"  front-end: success {fm['success']:.0f}, collisions {fm['collisions']:.0f}, "
        f"total distance {fm['total_distance']:.3f} m, total time {fm['total_time']:.0f} steps",
        f"  {'robot':>5} {'arrival':>7} {'comfort':>10} {'smooth':>9} {'energy':>9} "
        f"{'length':>8} {'solver':>9} {'feasible':>8} {'safe':>5} {'violation':>9}",
    ]
    for i in range(n):
        arrival = f"{int(res.arrival_step[i])}" if res.reached[i] else "-"
        lines.append(
            f"  {i:>5} {arrival:>7} {bm['cost_comfort'][i]:>10.3e} {bm['cost_smooth'][i]:>9.3f} "
            f"{bm['cost_energy'][i]:>9.3f} {bm['path_length'][i]:>8.3f} "
            f"{Reason(int(st.reason[i])).name.lower():>9} {bool(st.feasible[i])!s:>8} "
            f"{bool(st.safe[i])!s:>5} {float(st.max_violation[i]):>9.2e}"
        )
    if bool(np.any(np.asarray(st.reason) == Reason.MAX_ITER)):
        lines.append(
            "  solver: max_iter keeps the best feasible point seen when the interior point stops "
            "short of its tolerance (qp.Reason)"
        )
    lines.append(
        f"  min pairwise distance: waypoints {float(res.min_distance_waypoints):.3f} m, smooth "
        f"{float(res.min_distance_smooth):.3f} m (safe distance {res.safe_distance} m)"
    )
    if float(res.time_scale) != 1.0:
        lines.append(
            f"  stretched x{float(res.time_scale):g} to be drivable: the plan lasts "
            f"{float(res.duration):.2f} s"
        )
    lines += [f"  wrote {k:<12} {v}" for k, v in files.items()]
    return "\n".join(lines)


def _parser():
    import qp
    from envs import scenarios
    from masac_jax.frontends import FRONTENDS

    ap = parser("plan", __doc__)
    ap.add_argument("--scenario", default="crossing", help=f"one of {sorted(scenarios.SCENARIOS)}")
    ap.add_argument(
        "--scene-file",
        type=Path,
        default=None,
        help="JSON with 'starts' and 'goals' ([n_robots, 2] each), instead of --scenario",
    )
    ap.add_argument("--robots", type=int, default=None, help="team size of a scalable scenario")
    ap.add_argument("--arena", type=float, default=None, help="arena half-size (m)")
    ap.add_argument(
        "--frontend",
        default="pretrained",
        help=f"one of {list(FRONTENDS)}, a Policy.save directory or a training run directory",
    )
    ap.add_argument("--backend", default="min_snap_corridor", help=f"one of {list(qp.METHODS)}")
    add_solver(ap)
    ap.add_argument("--robot", type=int, default=0, help="robot of the profile figure")
    ap.add_argument("--boxes", action="store_true", help="draw the safety-zone boxes")
    ap.add_argument("--seed", type=int, default=0, help="key of random and jittered scenes")
    ap.add_argument("--out", type=Path, default=Path("out/plan"), help="output directory")
    return ap


def main(argv: list[str] | None = None) -> Any:
    """Plans, draws and saves; returns the ``PlanResult`` (NumPy). Raises ``ValueError`` for bad
    input, naming the flag or the robot."""
    args = _parser().parse_args(sys.argv[1:] if argv is None else argv)

    import jax

    import qp
    from envs import EnvParams
    from masac_jax import plotting
    from masac_jax.frontends import load_frontend
    from masac_jax.planner import HybridPlanner

    if args.backend not in qp.METHODS:
        raise ValueError(f"--backend must be one of {list(qp.METHODS)}, got {args.backend!r}")
    name, starts, goals, h = _scene(args)
    frontend, fe_label = load_frontend(args.frontend, EnvParams(arena_half_size=h))
    options = solver_options(args)
    planner = HybridPlanner(
        frontend,
        backend=args.backend,
        backend_options=options,
        env={"arena_half_size": h},
        **retime_option(args),
    )
    t0 = time.perf_counter()
    res = planner.plan(starts, goals, jax.random.PRNGKey(args.seed))
    jax.block_until_ready(res)
    elapsed = time.perf_counter() - t0
    res = res.to_numpy()

    n = starts.shape[0]
    if not 0 <= args.robot < n:
        raise ValueError(f"--robot must be in [0, {n}), got {args.robot}")
    args.out.mkdir(parents=True, exist_ok=True)
    files = {k: args.out / v for k, v in FILES.items()}
    title = f"{name}: {fe_label} + {args.backend}"
    boxes = None
    if args.boxes:
        defaults = qp.SmoothOptions()
        boxes = (
            options.get("half_length", defaults.half_length),
            options.get("half_width", defaults.half_width),
        )
    plotting.plot_plan(res, files["trajectories"], title=title, boxes=boxes)
    plotting.plot_profile(res, args.robot, files["profile"], title=f"robot {args.robot}: {title}")
    plotting.animate_plan(res, files["animation"])
    res.save(
        files["plan"],
        metadata={
            "scenario": name,
            "frontend": fe_label,
            "backend": args.backend,
            "backend_options": options,
            "seed": args.seed,
            "plan_seconds_including_compile": elapsed,
        },
    )
    print(_summary(title, res, elapsed, files))
    return res


cli = command(main)


if __name__ == "__main__":
    cli()
