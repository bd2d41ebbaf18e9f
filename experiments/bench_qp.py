"""Back-end solve-time benchmark: 50-segment corridor QPs, batched JAX solvers vs C OSQP.

    python -m experiments.bench_qp            # batches 1, 12, 64, 256 (a few minutes)
    python -m experiments.bench_qp --quick    # smoke run

One episode of the scripted front-end on a random scene gives 3 robots x 51 waypoints (dt 0.1 s,
50 segments); a pool of such trajectories is tiled to each batch size. Per batch size, in one
process: ``min_snap_corridor`` with the batched ADMM (default) and with jaxopt's BoxOSQP
(``lax.map``), the C ``osqp`` solver on the same reduced, scaled QP in a Python loop (one solver
set up once, then ``update(l, u)`` + warm start per problem), and the closed-form ``min_snap``.
Accuracy is against a tight reference (an interior-point solve in float64, KKT residual 1e-9) on
the pool: relative snap-cost error and the largest constraint violation (relative to the bound).
Times are per trajectory (both axes), medians of repeated calls after a warm-up call.
"""

from __future__ import annotations

import argparse
import time

import jax
import numpy as np

import qp
from envs import EnvParams, scenarios
from experiments.backend_table import rollout_waypoints
from qp.corridor import build_corridor_qp
from qp.reference import corridor_data, ipm_solve, osqp_solve, snap_cost_of

DT = 0.1


def _pool(n_traj: int, seed: int) -> np.ndarray:
    """``[n_traj, 51, 2]`` scripted-policy trajectories from random scenes."""
    params = EnvParams()
    keys = jax.random.split(jax.random.PRNGKey(seed), -(-n_traj // 3))
    wps = np.concatenate([rollout_waypoints(*scenarios.random(k), params) for k in keys])
    return wps[:n_traj]


def _data(w: np.ndarray) -> np.ndarray:
    return np.concatenate([w, np.zeros((w.shape[0], 4, 2))], axis=1).astype(np.float64)


def _reference(cq, pool: np.ndarray) -> np.ndarray:
    """Snap cost of the tight interior-point solution of every pool trajectory, ``[n]``."""
    d, lo, up, _ = corridor_data(cq, _data(pool))
    xs, res = ipm_solve(cq.g, lo, up)
    if res.max() > 1e-7:
        print(f"warning: reference KKT residual {res.max():.1e}")
    x = d @ cq.x_map.T + xs @ cq.x_xi.T
    c = x.reshape(pool.shape[0], 2, -1, cq.order + 1).transpose(0, 2, 3, 1)
    c[:, :, 0, :] += pool[:, :1, :]
    return snap_cost_of(cq, c)


def _time(fn, reps: int, budget: float) -> float:
    """Median wall time of ``fn()`` over up to ``reps`` calls within ``budget`` seconds."""
    ts = []
    t_end = time.perf_counter() + budget
    for _ in range(reps):
        t0 = time.perf_counter()
        fn()
        ts.append(time.perf_counter() - t0)
        if time.perf_counter() > t_end:
            break
    return float(np.median(ts))


def _accuracy(cq, coeffs: np.ndarray, viol: np.ndarray, j_ref: np.ndarray) -> dict[str, float]:
    n = min(coeffs.shape[0], j_ref.shape[0])
    j = snap_cost_of(cq, coeffs[:n])
    rel = np.abs(j - j_ref[:n]) / j_ref[:n]
    return {
        "rel_med": float(np.median(rel)),
        "rel_max": float(rel.max()),
        "viol": float(viol.max()),
    }


def _run_jax(name: str, w: np.ndarray, cq, j_ref: np.ndarray, budget: float, **kw) -> dict:
    """Times ``qp.smooth(w, DT, **kw)`` (first call, then the median of repeats) and scores it."""

    def fn():
        return jax.block_until_ready(qp.smooth(w, DT, **kw))

    t0 = time.perf_counter()
    tr = fn()
    first = time.perf_counter() - t0
    sec = _time(fn, 20, budget)
    st = tr.status
    acc = _accuracy(cq, np.asarray(tr.coeffs), np.asarray(st.max_violation), j_ref)
    it = np.asarray(st.iterations)
    return dict(
        solver=name,
        ms=1e3 * sec / w.shape[0],
        first_s=first,
        it_med=float(np.median(it)),
        it_max=int(it.max()),
        conv=float(np.mean(np.asarray(st.converged))),
        **acc,
    )


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--quick", action="store_true", help="smoke run: batches 1 and 12, small pool")
    ap.add_argument("--batches", type=int, nargs="*", default=None)
    ap.add_argument("--pool", type=int, default=None, help="distinct trajectories (default 64)")
    ap.add_argument("--boxosqp-max-batch", type=int, default=256, help="largest batch for BoxOSQP")
    ap.add_argument(
        "--tight-max-batch", type=int, default=12,
        help="largest batch for the slower C osqp rows (eps 1e-6; polish)",
    )  # fmt: skip
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    batches = args.batches or ([1, 12] if args.quick else [1, 12, 64, 256])
    pool_n = args.pool or (12 if args.quick else 64)
    budget = 0.5 if args.quick else 2.0
    t_start = time.perf_counter()

    opts = qp.SmoothOptions()
    cq = build_corridor_qp(tuple([DT] * 50), opts)
    pool = _pool(pool_n, args.seed)
    t0 = time.perf_counter()
    j_ref = _reference(cq, pool)
    print(
        f"pool: {pool_n} trajectories x 50 segments; QP per axis: {cq.num_vars} variables, "
        f"{cq.num_rows} rows; reference (interior point, float64): {time.perf_counter() - t0:.1f} s"
    )
    print(f"device: {jax.devices()[0].device_kind}, jax {jax.__version__}, x64 off (float32)\n")

    rows = []
    for b in batches:
        w = np.resize(pool, (b,) + pool.shape[1:]).astype(np.float32)  # tile the pool
        entries = []
        entries.append(_run_jax("jax ADMM (default)", w, cq, j_ref, budget))
        if b <= args.boxosqp_max_batch:
            entries.append(
                _run_jax("jaxopt BoxOSQP (lax.map)", w, cq, j_ref, budget, solver="boxosqp")
            )
        c_runs = [(opts.tol, False)]
        if b <= args.tight_max_batch:
            c_runs += [(opts.tol, True), (1e-6, False)]
        for eps, polish in c_runs:
            r = osqp_solve(cq, _data(w), eps=eps, max_iter=20000, polish=polish)
            viol = np.asarray(
                qp.corridor.violation(
                    qp.corridor.Static(tuple([DT] * 50), opts),
                    np.asarray(r.coeffs, np.float32),
                    _data(w).astype(np.float32),
                )
            )
            acc = _accuracy(cq, r.coeffs, viol, j_ref)
            entries.append(
                dict(
                    solver=f"C osqp eps={eps:g}" + (" + polish" if polish else ""),
                    ms=1e3 * r.seconds / b,
                    first_s=float("nan"),
                    it_med=float(np.median(r.iterations)),
                    it_max=int(r.iterations.max()),
                    conv=float(r.solved.mean()),
                    **acc,
                )
            )
        ms = _run_jax("closed-form min_snap", w, cq, j_ref, budget, method="min_snap")
        entries.append(ms | dict(first_s=float("nan"), rel_med=float("nan"), rel_max=float("nan")))
        entries[-1]["viol"] = float("nan")
        c_ms = next(e["ms"] for e in entries if e["solver"] == f"C osqp eps={opts.tol:g}")
        for e in entries:
            e["batch"] = b
            e["vs_c"] = e["ms"] / c_ms
        rows += entries
        print(f"batch {b}: done ({time.perf_counter() - t_start:.0f} s elapsed)")

    print(
        "\n| batch | solver | ms / trajectory | x C osqp | iterations (median / max) | converged |"
        " rel. snap-cost error (median / max) | max violation | first call (s) |"
        "\n|---|---|---|---|---|---|---|---|---|"
    )
    for e in rows:
        rel = "-" if np.isnan(e["rel_med"]) else f"{e['rel_med']:.1e} / {e['rel_max']:.1e}"
        viol = "-" if np.isnan(e["viol"]) else f"{e['viol']:.1e}"
        first = "-" if np.isnan(e["first_s"]) else f"{e['first_s']:.1f}"
        print(
            f"| {e['batch']} | {e['solver']} | {e['ms']:.2f} | {e['vs_c']:.2f} | "
            f"{e['it_med']:.0f} / {e['it_max']} | {e['conv']:.2f} | {rel} | {viol} | {first} |"
        )
    for b in batches:
        by = {e["solver"]: e for e in rows if e["batch"] == b}
        c = by[f"C osqp eps={opts.tol:g}"]["ms"]
        ratios = ", ".join(
            f"{name} {c / e['ms']:.1f}x faster"
            if e["ms"] < c
            else f"{name} {e['ms'] / c:.1f}x slower"
            for name, e in by.items()
            if name.startswith(("jax", "closed"))
        )
        print(f"batch {b}, against C osqp eps={opts.tol:g}: {ratios}")
    print(f"\ntotal {time.perf_counter() - t_start:.0f} s")


if __name__ == "__main__":
    main()
