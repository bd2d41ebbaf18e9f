"""Planning benchmark: ``HybridPlanner.plan`` per scene against RVO2, and the back-end's targets.

    python -m experiments.bench_plan                  # per-scene time at batch 1, 64, 256
    python -m experiments.bench_plan --targets        # safety / drivability / snap-cost targets
    python -m experiments.bench_plan --breakdown      # also: where one batch-256 call's time goes
    python -m experiments.bench_plan --quick          # smoke run of both

**Speed.** Random 3-robot scenes from a seed disjoint from the evaluation seed, planned by the
shipped policy and the default back-end (``min_snap_corridor`` with the world's rows): every batch
size plans the same scenes (all of them, in calls of that many scenes; a warm-up pass compiles,
then the median of repeated passes), so batch 1 is the mean over the scenes planned one at a
time, stretched scenes included. The RVO2 C++ library (``pyrvo``, one simulator per scene,
``world_config`` parameters, the episode's steps) runs on the same scenes in the same process. The
front-end alone (``polyline`` back-end) is timed too. ``--breakdown`` adds, for one call on all
the scenes, the time of each of ``plan``'s programs run alone (the front-end's rollouts, the
back-end on the front-end's timing, each stretched retry at its padded batch) against the whole
call, and the interior point's iteration counts.

**Targets.** For 3 robots (default arena, 50 steps; the first 64 scenes whose waypoints keep
``safe_distance``), 6 robots (default arena, 100 steps) and 12 robots (3 m arena, 100 steps), the
world back-end against the paper's corridor QP on the same waypoints: scenes whose smooth
trajectories come closer than ``safe_distance`` (sampled every 0.01 s), trajectories that need
more than the action bound (0.01 s samples of ``acc + (damping/dt) vel``; slack 1e-3) or exceed
the speed cap, the largest deviation when the world is driven with the plan's step actions, the
solver status, and the snap cost where no separation row binds, against the paper's QP (which
the world's robots cannot always follow, so the world's rows cost snap) and against the same QP
with the world's rows but no separation rows (what the separation rows alone cost).
"""

from __future__ import annotations

import argparse
import math
import os
import time

import jax
import jax.numpy as jnp
import numpy as np

import qp
from envs import EnvParams, MultiRobotEnv, scenarios
from experiments._cli import CORRIDORS, command_line, write_json
from masac_jax.baselines.orca import world_config
from masac_jax.evaluate import EVAL_SEED
from masac_jax.planner import HybridPlanner, PlanResult
from masac_jax.policy import load_pretrained
from qp.poly import snap_gram

SEED = 424_242
"""Root key of the held-out scenes (disjoint from ``EVAL_SEED`` and the training keys)."""
SLACK = 1e-3
"""Relative slack of the action and speed checks (the QP's tolerance)."""

assert SEED != EVAL_SEED


def _scenes(n: int, num: int, half: float, seed: int) -> tuple[np.ndarray, np.ndarray]:
    keys = jax.random.split(jax.random.PRNGKey(seed), num)
    s, g = jax.vmap(lambda k: scenarios.random(k, n, half))(keys)
    return np.asarray(s), np.asarray(g)


def _time(fn, reps: int) -> float:
    """Median wall time of ``fn()`` (any pytree of arrays, such as a list of ``PlanResult``) over
    ``reps`` calls, each waited for."""
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return float(np.median(ts))


def _interleaved(fns: list, reps: int) -> list[float]:
    """Median wall time of each of ``fns`` over ``reps`` rounds, each round calling every one of
    them once in turn (so a change in the host's speed during the run falls on all of them)."""
    ts = [[] for _ in fns]
    for _ in range(reps):
        for t, fn in zip(ts, fns, strict=True):
            t0 = time.perf_counter()
            jax.block_until_ready(fn())
            t.append(time.perf_counter() - t0)
    return [float(np.median(t)) for t in ts]


def rvo2_seconds(starts: np.ndarray, goals: np.ndarray, params: EnvParams) -> float:
    """Wall time of RVO2 (``pyrvo``) planning every scene, one simulator per scene: the episode's
    steps with RVO2's example preferred velocity (towards the goal, capped at the speed)."""
    import pyrvo

    cfg = world_config(params)
    t0 = time.perf_counter()
    for s, g in zip(starts.astype(np.float64), goals.astype(np.float64), strict=True):
        sim = pyrvo.RVOSimulator()
        sim.set_time_step(cfg.time_step)
        sim.set_agent_defaults(1e6, len(s), cfg.time_horizon, cfg.time_horizon, cfg.radius,
                               cfg.max_speed)  # fmt: skip
        for p in s:
            sim.add_agent((float(p[0]), float(p[1])))
        for _ in range(int(params.episode_length)):
            for i in range(len(s)):
                p = sim.get_agent_position(i).to_tuple()
                d = g[i] - np.asarray(p)
                n = math.hypot(d[0], d[1])
                d = d * (cfg.max_speed / n) if n > cfg.max_speed else d
                sim.set_agent_pref_velocity(i, (float(d[0]), float(d[1])))
            sim.do_step()
    return time.perf_counter() - t0


def speed(
    batches: list[int],
    reps: int,
    solver: str | None,
    pool: int | None = None,
    dense: bool = False,
    split: bool = False,
) -> dict:
    """Per-scene time at each batch size over the same ``pool`` scenes (default: the largest
    batch), planned in calls of ``batch`` scenes: a warm-up pass first (it compiles the batch's
    program and the stretching's sub-batch programs that these scenes use), then the median of
    ``reps`` timed passes. With ``dense``, the same planner with the interior point's dense float32
    Newton system (``ipm_linear="dense"``) is timed beside it; with ``split``, ``breakdown`` of
    one call on all the scenes is added. Returns the results (``experiments.report.plan_speed_md``
    and ``plan_breakdown_md`` render them)."""
    from experiments.report import plan_speed_md

    pool = max(batches) if pool is None else pool
    bad = [b for b in batches if b < 1 or pool % b]
    if bad:
        raise ValueError(f"--batches must divide the scene count {pool} (--scenes), got {bad}")
    policy = load_pretrained()
    params = EnvParams()
    full = HybridPlanner(policy, solver=solver)
    front = HybridPlanner(policy, backend="polyline")
    base = HybridPlanner(policy, solver=solver, backend_options={"ipm_linear": "dense"})
    starts, goals = _scenes(3, pool, 1.0, SEED)
    t_rvo = float(np.median([rvo2_seconds(starts, goals, params) for _ in range(reps)])) / pool
    res = {"scenes": pool, "reps": reps, "rvo2_ms": 1e3 * t_rvo, "batches": []}
    for b in batches:

        def run_all(planner, b=b):
            return [planner.plan(starts[i : i + b], goals[i : i + b]) for i in range(0, pool, b)]

        warm = run_all(full)  # compiles, stretching's programs included
        run_all(front)
        row = {
            "batch": b,
            "planner_ms": 1e3 * _time(lambda: run_all(full), reps) / pool,
            "frontend_ms": 1e3 * _time(lambda: run_all(front), reps) / pool,
            "stretched": sum(int(np.sum(np.asarray(r.time_scale) > 1)) for r in warm),
        }
        if dense:
            run_all(base)
            row["dense_ms"] = 1e3 * _time(lambda: run_all(base), reps) / pool
        res["batches"].append(row)
        print(f"batch {b}: {res['batches'][-1]}", flush=True)
    if split:
        res["breakdown"] = breakdown(full, starts, goals, reps)
    print("\n" + plan_speed_md(res))
    return res


def breakdown(planner: HybridPlanner, starts: np.ndarray, goals: np.ndarray, reps: int) -> dict:
    """Where one ``planner.plan(starts, goals)`` call on all the scenes goes: each of its jitted
    programs timed alone on that call's own inputs (the front-end's rollouts, the back-end on the
    front-end's timing, then each of the stretching's solves, ``HybridPlanner.retries``) and the
    whole call, after a warm-up, medians of ``reps`` rounds that call each in turn; and the
    interior point's iterations per trajectory, with the mean over the solver's groups
    (``SolverOptions.chunk`` trajectories) of each group's slowest, which sets how long the
    group's last, compacted stage runs (``qp.solvers.IPM_STAGES``).
    The whole call's time above the sum of its programs' is the host's part (validation,
    stretching's bookkeeping, dispatch)."""
    b, n = starts.shape[:2]
    s, g, key = jnp.asarray(starts), jnp.asarray(goals), jax.random.PRNGKey(0)
    front = planner._program("plan", b, n)
    wp = front(s, g, key)["waypoints"]
    first = planner._program("backend", b, n)
    out = first(wp)
    stages = [
        {"stage": "front-end rollouts", "scenes": b, "batch": b},
        {"stage": "back-end on the front-end's timing", "scenes": b, "batch": b},
    ]
    fns = [lambda: front(s, g, key), lambda: first(wp)]
    iters = np.asarray(out["status"].iterations).reshape(-1)
    for r in planner.retries(wp, out["status"].feasible):
        stages.append(
            {
                "stage": f"retry at {r.scale:g} x dt",
                "scenes": int(r.todo.size),
                "batch": int(r.idx.size),
                "feasible": int(r.ok.sum()),
            }
        )
        fns.append(lambda prog=r.program, w=wp[r.idx]: prog(w))
    planner.plan(starts, goals)
    *parts, whole = _interleaved([*fns, lambda: planner.plan(starts, goals)], reps)
    for st, t in zip(stages, parts, strict=True):
        st["ms_per_scene"] = 1e3 * t / b
    chunk = int(planner.solver_options.chunk) or iters.size
    group_max = [iters[i : i + chunk].max() for i in range(0, iters.size, chunk)]
    res = {
        "scenes": b,
        "reps": reps,
        "stages": stages,
        "plan_ms_per_scene": 1e3 * whole / b,
        "iterations": {
            "mean": float(iters.mean()),
            "median": float(np.median(iters)),
            "p90": float(np.percentile(iters, 90)),
            "max": int(iters.max()),
            "group": chunk,
            "group_slowest_mean": float(np.mean(group_max)),
        },
    }
    print(f"breakdown: {res}", flush=True)
    return res


def _peak_action(traj: qp.Trajectory, params: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    act, spd = qp.action_profile(traj, params, interval=0.01)
    return np.asarray(act), np.asarray(spd)


def _drive_deviation(res: PlanResult, params: EnvParams) -> np.ndarray:
    """Largest distance ``[B]`` between the world driven by the plan's step actions (clipped to
    the action range, as the world does) and the plan, at every whole step of each scene's own
    plan (a stretched plan is driven to its end)."""
    env = MultiRobotEnv()
    traj = res.trajectory
    actions = jnp.swapaxes(qp.step_actions(traj, params), -2, -3)  # [B, S, N, 2]
    steps = actions.shape[-3]
    own = np.floor(res.duration / float(params.dt) + 1e-6).astype(int)  # [B]
    own = np.minimum(own, steps)
    plan = jnp.swapaxes(traj.evaluate(jnp.arange(1, steps + 1) * params.dt), -2, -3)
    start = traj.evaluate(jnp.zeros(1))[..., 0, :]  # [B, N, 2]

    def drive(p0, acts):
        _, st = env.init_state(p0, p0, params)

        def step(st, a):
            _, st, *_ = env.step_env(None, st, a, params)
            return st, st.pos

        return jax.lax.scan(step, st, acts)[1]

    driven = jax.jit(jax.vmap(drive))(start, actions)
    dev = np.asarray(jnp.max(jnp.linalg.norm(driven - plan, axis=-1), axis=-1))  # [B, S]
    mask = np.arange(1, dev.shape[-1] + 1)[None] <= own[:, None]  # past a scene's end: not its plan
    return np.max(np.where(mask, dev, 0.0), axis=-1)


def _snap(traj: qp.Trajectory) -> np.ndarray:
    """The snap cost of every trajectory (``[...]``): segment ``k`` of each axis contributes
    ``T_k^-7 c^T H c`` (``qp.poly.snap_gram``, Eq. (17)) with its own duration ``T_k``, so a
    stretched scene's cost falls as ``scale**-7``."""
    c = np.asarray(traj.coeffs, np.float64)  # [..., K, n+1, 2]
    per_segment = np.einsum("...kia,ij,...kja->...k", c, snap_gram(traj.order), c)
    return np.sum(per_segment * np.asarray(traj.durations, np.float64) ** -7.0, axis=-1)


def targets(
    n: int, half: float, steps: int, num: int, solver: str | None, figure: str | None = None
) -> dict:
    """The figures of the module doc for ``num`` scenes of ``n`` robots, printed and returned
    (the ``sizes`` entries of ``--out``); with ``figure``, a picture
    (``masac_jax.plotting.plot_backends``) of the scene where the paper's QP comes closest below
    ``safe_distance`` while ours keeps it: its waypoints, the paper's plan, ours."""
    policy = load_pretrained()
    env = {"arena_half_size": half, "episode_length": steps}
    new = HybridPlanner(policy, env=env, solver=solver)
    paper = HybridPlanner(policy, env=env, backend_options=CORRIDORS["paper"], solver="admm")
    no_sep = HybridPlanner(policy, env=env, backend_options={"separation": False}, solver=solver)
    params = new.env_params(n)
    pool = 3 * num if n == 3 else num
    starts, goals = _scenes(n, pool, half, SEED + n)
    front = HybridPlanner(policy, backend="polyline", env=env).plan(starts, goals)
    wp_dist = np.asarray(front.min_distance_waypoints)
    keep = wp_dist >= params.safe_distance
    if n == 3:  # the first `num` scenes whose waypoints keep safe_distance
        idx = np.flatnonzero(keep)[:num]
    else:  # every scene, flagged ones counted
        idx = np.arange(num)
    starts, goals = starts[idx], goals[idx]
    keep = keep[idx]
    t0 = time.perf_counter()
    r_new = new.plan(starts, goals)
    t_new = time.perf_counter() - t0
    r_paper = paper.plan(starts, goals)
    if not np.allclose(r_new.waypoints, r_paper.waypoints):
        raise AssertionError("the two planners saw different waypoints")
    safe = float(params.safe_distance)
    out = {
        "robots": n, "arena": 2 * half, "steps": steps, "scenes": len(idx),
        "kept": int(keep.sum()), "planned_s": round(t_new, 1), "backends": {},
    }  # fmt: skip
    for name, r in (("paper", r_paper), ("ours", r_new)):
        sep = np.asarray(r.min_distance_smooth)
        act, spd = _peak_action(r.trajectory, params)
        out["backends"][name] = {
            "broken": int(((sep < safe) & keep).sum()),
            "broken_all": int((sep < safe).sum()),
            "min_distance_kept": float(sep[keep].min()) if keep.any() else None,
            "action_over": float(np.mean(act > 1 + SLACK)),
            "peak_action": float(act.max()),
            "speed_over": float(np.mean(spd > float(params.max_speed) * (1 + SLACK))),
            "drive_deviation": float(_drive_deviation(r, params).max()),
        }
    st = r_new.status
    reason = np.bincount(np.asarray(st.reason).ravel(), minlength=len(qp.Reason))
    scale = np.asarray(r_new.time_scale)
    scene = st.per_scene()
    out["status"] = {
        "trajectories": int(reason.sum()),
        "reasons": {r.name: int(reason[r]) for r in qp.Reason if reason[r]},
        "feasible": float(np.mean(np.asarray(st.feasible))),
        "safe": float(np.mean(np.asarray(st.safe))),
        "relaxed": int(np.sum(st.relaxed)),
        "crowded": int(np.sum(st.crowded)),
        "separation_binding": int(np.sum(st.separation_active)),
        "ipm_median": float(np.median(st.iterations)),
        "ipm_max": int(np.max(st.iterations)),
        "scenes_safe": int(np.sum(scene.safe)),
        "scenes_feasible": int(np.sum(scene.feasible)),
        "scenes_fallback": int(np.sum(scene.fallback)),
        "retimed": {f"{f:g}": int(np.sum(np.isclose(scale, f))) for f in np.unique(scale) if f > 1},
        # re-planned: not feasible on the front-end's timing (then stretched, or still infeasible)
        "scenes_infeasible_on_timing": int(np.sum(scale > 1) + np.sum(~np.asarray(scene.feasible))),
    }
    if figure:
        out["figure"] = _separation_figure(front, idx, keep, r_paper, r_new, safe, figure)
    r_nosep = no_sep.plan(starts, goals)
    # the snap cost is compared on the front-end's timing only (a stretched plan is cheaper)
    j_new = _snap(r_new.trajectory)
    free = ~np.asarray(st.separation_active) & np.asarray(st.converged) & (scale == 1.0)[:, None]
    out["snap"] = {}
    for name, r_ref in (("paper", r_paper), ("no_separation", r_nosep)):
        both = (
            free
            & np.asarray(r_ref.status.converged)
            & (np.asarray(r_ref.time_scale) == 1.0)[:, None]
        )
        rel = j_new[both] / _snap(r_ref.trajectory)[both] - 1.0
        out["snap"][name] = {
            "trajectories": int(rel.size),
            "median": float(np.median(rel)) if rel.size else None,
            "max": float(rel.max()) if rel.size else None,
            "within_2pct": float(np.mean(rel <= 0.02)) if rel.size else None,
        }
    from experiments.report import backend_status_md, backend_targets_md

    print(f"\n## {n} robots, arena {2 * half:g} m, {steps} steps: {len(idx)} scenes, "
          f"{out['kept']} whose waypoints keep {safe} m (planned in {t_new:.1f} s)\n")  # fmt: skip
    print(backend_targets_md({"sizes": [out]}) + "\n\n" + backend_status_md({"sizes": [out]}))
    return out


def _separation_figure(
    front, idx, keep, r_paper, r_new, safe: float, path: str
) -> dict[str, float | int | str] | None:
    """Draws the scene where the paper's QP comes closest below ``safe`` while ours keeps it;
    returns its index among the planned scenes and its closest approaches (waypoints, the paper's
    plan, ours), or ``None`` when there is no such scene."""
    import jax

    from masac_jax.plotting import plot_backends

    paper_d = np.asarray(r_paper.min_distance_smooth)
    new_d = np.asarray(r_new.min_distance_smooth)
    lost = keep & (paper_d < safe) & (new_d >= safe)
    if not lost.any():
        print(f"no scene where the paper's QP loses {safe} m and ours keeps it: no figure")
        return None
    b = int(np.flatnonzero(lost)[np.argmin(paper_d[lost])])
    wp = jax.tree.map(lambda x: x[idx], front.to_numpy())
    plot_backends(
        {
            "front-end waypoints (polyline)": wp,
            "paper's corridor QP": r_paper,
            "corridor QP with the world's and separation rows": r_new,
        },
        path,
        scene=b,
        safe_distance=safe,
    )
    print(f"wrote {path}: scene {b}, paper's QP {paper_d[b]:.3f} m")
    return {
        "path": path,
        "scene": b,
        "waypoints_min_distance": float(np.asarray(front.min_distance_waypoints)[idx][b]),
        "paper_min_distance": float(paper_d[b]),
        "ours_min_distance": float(new_d[b]),
    }


def _write(path: str, solver: str | None, seconds: float, **results) -> None:
    """The results file of either mode: the command, scenes' key, solver, machine and time."""
    import platform

    doc = {
        "command": command_line("bench_plan"),
        "seed": SEED,
        "solver": solver or qp.SolverOptions().solver,
        "device": jax.devices()[0].device_kind,
        "machine": f"{platform.machine()}, {os.cpu_count()} cores",
        "jax": jax.__version__,
        "seconds": round(seconds),
        **results,
    }
    write_json(path, doc)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run: batches 1 and 4, 4 scenes")
    ap.add_argument("--targets", action="store_true", help="the safety and drivability targets")
    ap.add_argument("--batches", type=int, nargs="*", default=None)
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument(
        "--scenes",
        type=int,
        default=None,
        help="speed: scenes every batch size plans (default: the largest batch)",
    )
    ap.add_argument("--solver", default=None, help=f"one of {qp.SOLVERS} (default: the library's)")
    ap.add_argument(
        "--dense",
        action="store_true",
        help="speed: also time the planner with the dense float32 Newton system "
        "(ipm_linear='dense') beside the default, in the same process",
    )
    ap.add_argument(
        "--breakdown",
        action="store_true",
        help="speed: also time each of plan's programs alone in one call on all the scenes",
    )
    ap.add_argument(
        "--sizes", type=int, nargs="*", default=[3, 6, 12], help="--targets: team sizes (3, 6, 12)"
    )
    ap.add_argument(
        "--figure",
        default=None,
        help="--targets: write a picture of a 3-robot scene where the paper's QP loses the "
        "separation and ours keeps it to this path",
    )
    ap.add_argument(
        "--out",
        default=None,
        help="write the results as JSON here (committed: docs/results/backend/targets.json with "
        "--targets, docs/results/backend/speed.json without; experiments.report renders them "
        "into the documents)",
    )
    args = ap.parse_args()
    t0 = time.perf_counter()
    if args.targets:
        num = 4 if args.quick else 64
        sizes = {3: (1.0, 50), 6: (1.0, 100), 12: (1.5, 100)}
        bad = [n for n in args.sizes if n not in sizes]
        if bad:
            raise ValueError(f"--sizes must be of {list(sizes)}, got {bad}")
        results = []
        for n in args.sizes:
            half, steps = sizes[n]
            results.append(
                targets(n, half, steps, num, args.solver, args.figure if n == 3 else None)
            )
            if args.out:  # after every size, so a stopped run keeps what it measured
                _write(args.out, args.solver, time.perf_counter() - t0, sizes=results)
    else:
        batches = args.batches or ([1, 4] if args.quick else [1, 64, 256])
        res = speed(
            batches,
            1 if args.quick else args.reps,
            args.solver,
            args.scenes,
            args.dense,
            args.breakdown,
        )
        if args.out:
            _write(args.out, args.solver, time.perf_counter() - t0, speed=res)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
