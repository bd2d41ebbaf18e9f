"""Back-end solve-time benchmark: the corridor QP with the world's rows, JAX solvers vs C OSQP.

    python -m experiments.bench_qp            # batches 1, 64, 256 scenes; episode-length sweep
    python -m experiments.bench_qp --quick    # smoke run
    python -m experiments.bench_qp --batches 256 --solvers auto --segments   # one part

Run from the repository root (it uses the references of ``tests/qp_reference.py``).

**Problems.** The shipped policy plans held-out random 3-robot scenes (51 waypoints, 50 segments);
each robot's QP has the world's action, step-action and arena rows and the separation rows against
its teammates (``qp.smooth(waypoints, 0.1, world=EnvParams())``). Per batch size (scenes), in one
process: the default solver (``auto``: the interior point with its banded float64 Newton system),
the interior point with the dense float32 one (``dense``), ADMM with the per-sample projection,
jaxopt's BoxOSQP (small batches only) and C OSQP (``osqp``, eps 1e-3, at most ``--c-iters``
iterations, a Python loop that updates one solver's matrix and bounds per problem, on at most
``--c-max`` problems: its time per problem does not depend on the batch) on exactly the same
scaled reduced problems. Accuracy is against a float64 interior point (KKT residual 1e-9):
relative snap-cost error and the largest violation (relative to the bound). Times are per
trajectory, the median of repeated calls after a first (compiling) call.

**Episode length.** The same at 50, 100 and 200 segments (a robot driven by the world with
saturated actions, one trajectory per problem, no separation): the default solver (its banded
Newton system: cost per step ~ segments), the interior point with the dense whitened Newton system
(cost per step ~ segments^2 to ^3), C OSQP on the same dense problem, and C OSQP
on the sparse form (the polynomial coefficients with the equalities as rows and every row local;
cost per iteration ~ segments).
"""

from __future__ import annotations

import argparse
import time

import jax
import jax.numpy as jnp
import numpy as np

import qp
from envs import EnvParams, MultiRobotEnv, scenarios
from masac_jax.planner import HybridPlanner
from masac_jax.policy import load_pretrained
from qp.corridor import Static
from qp.structure import equality_constraints, make_layout
from tests.qp_reference import coefficients, ipm_solve, osqp_solve, problem, snap_cost_of

DT = 0.1
SEED = 424_243
"""Root key of the held-out scenes (disjoint from the evaluation seed 20221017)."""


def _pool(scenes: int) -> np.ndarray:
    """``[scenes, 3, 51, 2]`` waypoints of the shipped policy on random scenes."""
    keys = jax.random.split(jax.random.PRNGKey(SEED), scenes)
    s, g = jax.vmap(lambda k: scenarios.random(k, 3))(keys)
    return np.asarray(HybridPlanner(load_pretrained(), backend="polyline").plan(s, g).waypoints)


def _time(fn, reps: int) -> tuple[float, float]:
    """First-call time and the median of ``reps`` further calls, seconds."""
    t0 = time.perf_counter()
    jax.block_until_ready(fn())
    first = time.perf_counter() - t0
    ts = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        ts.append(time.perf_counter() - t0)
    return first, float(np.median(ts))


def _accuracy(cq, coeffs: np.ndarray, viol: np.ndarray, j_ref: np.ndarray) -> str:
    """Snap-cost error against the reference where it solved (``j_ref`` NaN elsewhere), and
    the largest violation."""
    n = min(coeffs.shape[0], j_ref.shape[0])
    ok = np.isfinite(j_ref[:n])
    rel = np.abs(snap_cost_of(cq, coeffs[:n][ok]) - j_ref[:n][ok]) / j_ref[:n][ok]
    return f"{np.median(rel):.1e} / {rel.max():.1e} | {viol.max():.1e}"


SOLVER_LABELS = {
    "auto": "interior point (auto: banded float64 Newton system)",
    "dense": "interior point, dense float32 Newton system",
    "admm": "ADMM + projection",
    "boxosqp": "jaxopt BoxOSQP",
}
SOLVER_OPTIONS = {
    "auto": {},
    "dense": {"solver": "ipm", "ipm_linear": "dense"},
    "admm": {"solver": "admm"},
    "boxosqp": {"solver": "boxosqp"},
}
"""``qp.smooth`` options of each ``--solvers`` entry."""


def batches(
    sizes: list[int], reps: int, c_max: int, box_max: int, solvers: list[str], c_iters: int
) -> None:
    world = EnvParams()
    pool = _pool(max(sizes))
    st = Static(tuple([DT] * 50), qp.SmoothOptions(), qp.SolverOptions(), qp.WorldModel(), 3)
    cq = st.qp
    ref_n = min(len(pool), max(8, c_max // 3))
    pb_ref = problem(st, pool[:ref_n])
    t0 = time.perf_counter()
    xs, res = ipm_solve(pb_ref)
    solved = res < 1e-6
    j_ref = np.where(solved, snap_cost_of(cq, coefficients(pb_ref, xs)), np.nan)
    print(f"QP per trajectory: {2 * cq.num_vars} variables, {2 * cq.num_rows} rows + "
          f"{pb_ref.rows.normal.shape[1] * pb_ref.rows.normal.shape[2]} separation rows; "
          f"reference (float64 interior point, {3 * ref_n} trajectories, {int(solved.sum())} "
          f"solved, KKT residual {res[solved].max():.0e}, the rest without a feasible point): "
          f"{time.perf_counter() - t0:.0f} s")  # fmt: skip
    print(f"device: {jax.devices()[0].device_kind}, jax {jax.__version__}, float32; C OSQP: at "
          f"most {c_iters} iterations\n")  # fmt: skip
    print("| scenes | solver | ms / trajectory | x C osqp | first call (s) | converged | steps "
          "(median / max) | rel. snap-cost error (median / max) | max violation |")  # fmt: skip
    print("|---:|---|---:|---:|---:|---:|---:|---:|---:|")
    for b in sizes:
        w = pool[:b]
        n_s = max(1, min(b, c_max // 3))  # scenes C OSQP solves
        pb = problem(st, w[:n_s])
        r = osqp_solve(pb, eps=1e-3, max_iter=c_iters)
        c_ms = 1e3 * r.seconds / pb.num
        c_coeffs = coefficients(pb, r.xi)
        data = np.concatenate([w[:n_s].reshape(-1, 51, 2), np.zeros((pb.num, 4, 2))], 1)
        c_viol = np.asarray(qp.corridor.violation(
            st, jnp.asarray(c_coeffs, jnp.float32), jnp.asarray(data, jnp.float32),
            jnp.asarray(w[:n_s], jnp.float32)))  # fmt: skip
        rows, ms_of = [], {}
        for solver in solvers:
            if solver == "boxosqp" and b > box_max:
                continue
            kw = SOLVER_OPTIONS[solver]
            fn = lambda w=w, kw=kw: qp.smooth(w, DT, world=world, **kw)  # noqa: E731
            first, sec = _time(fn, reps)
            tr = fn()
            st_ = tr.status
            ms = ms_of[solver] = 1e3 * sec / (3 * b)
            it = np.asarray(st_.iterations)
            acc = _accuracy(cq, np.asarray(tr.coeffs).reshape(-1, 50, 6, 2),
                            np.asarray(st_.max_violation), j_ref)  # fmt: skip
            rows.append(f"| {b} | {SOLVER_LABELS[solver]} | {ms:.2f} | {ms / c_ms:.2f} | "
                        f"{first:.1f} | "
                        f"{100 * np.mean(np.asarray(st_.converged)):.0f} % | "
                        f"{np.median(it):.0f} / {it.max()} | {acc} |")  # fmt: skip
        c_acc = _accuracy(cq, c_coeffs, c_viol, j_ref)
        rows.append(f"| {b} | C osqp eps 1e-3 ({pb.num} traj.) | {c_ms:.2f} | 1.00 | - | "
                    f"{100 * np.mean(r.solved):.0f} % | {np.median(r.iterations):.0f} / "
                    f"{r.iterations.max()} | {c_acc} |")  # fmt: skip
        print("\n".join(rows), flush=True)
        if "auto" in ms_of:
            ratio = c_ms / ms_of["auto"]
            print(f"scenes {b}: the interior point is {ratio:.1f}x C osqp's time per trajectory")
        if "auto" in ms_of and "dense" in ms_of:
            ratio = ms_of["dense"] / ms_of["auto"]
            print(f"scenes {b}: the banded Newton system is {ratio:.2f}x faster than the dense one")


def _saturated(steps: int) -> np.ndarray:
    """``[1, steps + 1, 2]``: one robot driven by the world with bang-bang actions."""
    env = MultiRobotEnv()
    params = EnvParams(num_robots=1, arena_half_size=50.0, episode_length=steps)
    t = np.arange(steps) * DT
    a = np.stack([np.sign(np.sin(2 * np.pi * t / 3.1)), np.sign(np.cos(2 * np.pi * t / 4.3))], -1)
    p0 = jnp.zeros((1, 2))
    _, state = env.init_state(p0, p0, params)

    def step(st, act):
        _, st, *_ = env.step_env(None, st, act[None], params)
        return st, st.pos[0]

    _, pos = jax.lax.scan(step, state, jnp.asarray(a, jnp.float32))
    return np.concatenate([np.zeros((1, 1, 2)), np.asarray(pos)[None]], 1)


def _sparse_osqp(
    steps: int, waypoints: np.ndarray, world: qp.WorldModel, c_iters: int
) -> tuple[float, int]:
    """C OSQP on the sparse form of one trajectory's QP (both axes): the polynomial coefficients
    as variables, the equalities (start, end, continuity) as rows with ``l = u``, every sample row
    local to its segment. Returns seconds (setup included) and iterations."""
    import osqp
    import scipy.sparse as sp

    opts = qp.SmoothOptions()
    st = Static(tuple([DT] * steps), opts, qp.SolverOptions(), world, 1)
    cq = st.qp
    lay = make_layout(st.step_durations, 1)
    a_eq, b_eq = equality_constraints(lay, opts.order, opts.continuity, pinned=False)
    data = np.concatenate([waypoints[0], np.zeros((4, 2))], 0)  # [D, 2]
    rs = cq.rows
    center = rs.center @ data  # [R, 2]
    lo = center - rs.half.T
    hi = center + rs.half.T
    h = world.arena_half_size
    box = (rs.kind == 0)[:, None]
    lo, hi = np.where(box, np.maximum(lo, -h), lo), np.where(box, np.minimum(hi, h), hi)
    eye2 = sp.identity(2, format="csc")
    a = sp.vstack([sp.kron(eye2, sp.csc_matrix(a_eq)), sp.kron(eye2, sp.csc_matrix(rs.eval))])
    rhs = b_eq @ data
    lower = np.concatenate([rhs[:, 0], rhs[:, 1], lo[:, 0], lo[:, 1]])
    upper = np.concatenate([rhs[:, 0], rhs[:, 1], hi[:, 0], hi[:, 1]])
    hess = sp.kron(eye2, sp.csc_matrix(cq.hessian))
    t0 = time.perf_counter()
    s = osqp.OSQP()
    s.setup(P=sp.csc_matrix(hess), q=np.zeros(hess.shape[0]), A=a.tocsc(), l=lower, u=upper,
            eps_abs=1e-3, eps_rel=1e-3, max_iter=c_iters, verbose=False)  # fmt: skip
    res = s.solve(raise_error=False)
    return time.perf_counter() - t0, int(res.info.iter)


def lengths(segments: list[int], batch: int, reps: int, c_iters: int) -> None:
    world = EnvParams(arena_half_size=50.0)
    wm = qp.WorldModel.from_env(world)
    print(
        "\n| segments | variables / rows per axis | interior point, batch "
        f"{batch} (ms / traj.) | steps | dense Newton system, batch {batch} (ms / traj.) | steps "
        "| C osqp dense (ms) | its | C osqp sparse (ms) | its |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for k in segments:
        w = _saturated(k).astype(np.float32)
        wb = np.repeat(w, batch, 0)
        fn = lambda wb=wb: qp.smooth(wb, DT, world=world)  # noqa: E731
        _, sec = _time(fn, reps)
        tr = fn()
        fd = lambda wb=wb: qp.smooth(wb, DT, world=world, ipm_linear="dense")  # noqa: E731
        _, sec_d = _time(fd, reps)
        it_d = int(np.max(fd().status.iterations))
        st = Static(tuple([DT] * k), qp.SmoothOptions(), qp.SolverOptions(), wm, 1)
        r = osqp_solve(problem(st, w), eps=1e-3, max_iter=c_iters)
        t_sparse, it_sparse = _sparse_osqp(k, w, wm, c_iters)
        print(
            f"| {k} | {st.qp.num_vars} / {st.qp.num_rows} | {1e3 * sec / batch:.1f} | "
            f"{int(np.max(tr.status.iterations))} | {1e3 * sec_d / batch:.1f} | {it_d} | "
            f"{1e3 * r.seconds / 2:.1f} | "
            f"{int(r.iterations.max())} | {1e3 * t_sparse:.1f} | {it_sparse} |",
            flush=True,
        )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run: batches 1 and 4, 50 segments")
    ap.add_argument(
        "--batches",
        type=int,
        nargs="*",
        default=None,
        help="scenes (3 robots each; default 1 64 256, none given: skip this part)",
    )
    ap.add_argument(
        "--solvers",
        nargs="+",
        choices=list(SOLVER_LABELS),
        default=list(SOLVER_LABELS),
        help="JAX solvers timed beside C OSQP (listed in this order, whatever the order given)",
    )
    ap.add_argument(
        "--c-max",
        type=int,
        default=None,
        help="most problems C OSQP solves per batch (default 48, with --quick 6)",
    )
    ap.add_argument(
        "--c-iters",
        type=int,
        default=20000,
        help="C OSQP's iteration cap (a scene with no feasible point runs to it)",
    )
    ap.add_argument("--boxosqp-max", type=int, default=4, help="largest batch for BoxOSQP")
    ap.add_argument(
        "--segments",
        type=int,
        nargs="*",
        default=None,
        help="episode lengths of the sweep (default 50 100 200, none given: skip the sweep)",
    )
    ap.add_argument("--reps", type=int, default=3)
    args = ap.parse_args()
    if args.c_iters < 1:
        ap.error(f"--c-iters must be >= 1, got {args.c_iters}")
    sizes = ([1, 4] if args.quick else [1, 64, 256]) if args.batches is None else args.batches
    solvers = [s for s in SOLVER_LABELS if s in args.solvers]  # the table's order, once each
    t0 = time.perf_counter()
    if sizes:
        c_max = (6 if args.quick else 48) if args.c_max is None else args.c_max
        batches(
            sizes, 1 if args.quick else args.reps, c_max, args.boxosqp_max, solvers, args.c_iters
        )
    segs = ([50] if args.quick else [50, 100, 200]) if args.segments is None else args.segments
    if segs:
        lengths(segs, 4 if args.quick else 16, 1 if args.quick else args.reps, args.c_iters)
    print(f"\ntotal {time.perf_counter() - t0:.0f} s")


if __name__ == "__main__":
    main()
