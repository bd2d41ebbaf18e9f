"""Back-end (qp/): every method against an independent check (Section III, Table V); the paper's
corridor QP (no world), its status, and the options."""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qp_reference import coefficients, ipm_solve, osqp_solve, problem, snap_cost_of

import qp
from envs import EnvParams
from qp import solvers
from qp.corridor import Static
from qp.poly import falling

DT = 0.1


def _path(n: int = 31, seed: int = 0, amp: float = 0.08) -> np.ndarray:
    """A feasible front-end-like path: rest to rest over ``(n-1) dt``, with a zig-zag."""
    rng = np.random.default_rng(seed)
    tau = np.linspace(0.0, 1.0, n)
    step = 3 * tau**2 - 2 * tau**3
    base = np.stack([0.8 * step, 0.3 * step + 0.1 * np.sin(4 * tau)], -1)
    zig = rng.uniform(-amp, amp, (n, 2))
    zig[0] = zig[-1] = 0.0
    return (base + zig).astype(np.float32)


@pytest.fixture(scope="module")
def team() -> np.ndarray:
    """Three robots, ``[3, 31, 2]``."""
    return np.stack([_path(seed=s) + np.float32(0.5 * s) for s in range(3)])


def _joint_limits(traj: qp.Trajectory, d: int) -> tuple[np.ndarray, np.ndarray]:
    """``d``-th derivative at the end of segment k-1 and the start of segment k, per joint."""
    c = np.asarray(traj.coeffs, np.float64)  # [..., K, n+1, 2]
    t = np.asarray(traj.durations, np.float64)[..., None]  # [..., K, 1]
    n = c.shape[-2] - 1
    end = sum(falling(i, d) * c[..., i, :] for i in range(d, n + 1)) / t**d  # s = 1
    start = math.factorial(d) * c[..., d, :] / t**d  # s = 0
    return end[..., :-1, :], start[..., 1:, :]


def _data(w: np.ndarray) -> np.ndarray:
    w = np.asarray(w, np.float64).reshape(-1, w.shape[-2], 2)
    return np.concatenate([w, np.zeros((w.shape[0], 4, 2))], axis=1)


# ----------------------------------------------------------------------------- interpolation


def test_min_snap_interpolates_exactly(team):
    tr = qp.smooth(team, DT, method="min_snap")
    t = np.arange(team.shape[1]) * DT
    np.testing.assert_allclose(tr.evaluate(t), team, atol=2e-5)
    assert tr.coeffs.shape == (3, 30, 6, 2) and tr.durations.shape == (3, 30)
    assert bool(jnp.all(tr.status.converged)) and not bool(jnp.any(tr.status.fallback))


def test_polyline_is_linear_interpolation(team):
    tr = qp.smooth(team, DT, method="polyline")
    t = np.linspace(0.0, 3.0, 77)
    ref = np.stack(
        [np.stack([np.interp(t, np.arange(31) * DT, w[:, a]) for a in range(2)], -1) for w in team]
    )
    np.testing.assert_allclose(tr.evaluate(t), ref, atol=1e-6)


def test_cubic_spline_matches_scipy(team):
    from scipy.interpolate import CubicSpline

    tr = qp.smooth(team, DT, method="cubic_spline")
    t = np.linspace(0.0, 3.0, 121)
    ref = CubicSpline(np.arange(31) * DT, team.astype(np.float64), axis=1, bc_type="clamped")
    np.testing.assert_allclose(tr.evaluate(t), ref(t), atol=1e-5)
    np.testing.assert_allclose(tr.evaluate(t, 1), ref(t, 1), atol=2e-3)


@pytest.mark.parametrize(
    "method,cont", [("min_snap", 3), ("min_snap_corridor", 3), ("cubic_spline", 2)]
)
def test_continuity_and_boundary_conditions(team, method, cont):
    tr = qp.smooth(team, DT, method=method)
    for d in range(cont + 1):
        left, right = _joint_limits(tr, d)
        scale = max(1.0, float(np.abs(left).max()))
        np.testing.assert_allclose(left, right, atol=2e-5 * scale, err_msg=f"derivative {d}")
    total = 3.0
    np.testing.assert_allclose(tr.evaluate([0.0, total]), team[:, [0, -1]], atol=2e-5)
    v = np.asarray(tr.evaluate([0.0, total], 1))
    np.testing.assert_allclose(v, 0.0, atol=2e-4)
    if method != "cubic_spline":
        np.testing.assert_allclose(tr.evaluate([0.0, total], 2), 0.0, atol=2e-3)


def test_boundary_states_are_honoured(team):
    v0, a1 = np.array([0.2, -0.1]), np.array([0.3, 0.2])
    for method in ("min_snap", "min_snap_corridor"):
        tr = qp.smooth(team, DT, method=method, start_vel=v0, end_acc=a1)
        # float32: an acceleration is a coefficient times 1/T^2 = 100, so ~1e-5 becomes ~1e-3.
        np.testing.assert_allclose(
            tr.evaluate([0.0], 1)[:, 0], np.broadcast_to(v0, (3, 2)), atol=1e-4
        )
        np.testing.assert_allclose(
            tr.evaluate([3.0], 2)[:, 0], np.broadcast_to(a1, (3, 2)), atol=5e-3
        )


# ----------------------------------------------------------------------------- corridor QP


def test_corridor_samples_inside_boxes_and_bounds(team):
    opts = qp.SmoothOptions()
    tr = qp.smooth(team, DT)
    assert bool(jnp.all(tr.status.converged)) and not bool(jnp.any(tr.status.fallback))
    t = np.arange(0, 61) * opts.sample_interval
    p = np.asarray(tr.evaluate(t), np.float64)
    centre = np.stack(
        [np.stack([np.interp(t, np.arange(31) * DT, w[:, a]) for a in range(2)], -1) for w in team]
    )
    tol = 1e-4
    half = np.array([opts.half_length, opts.half_width])
    assert np.all(np.abs(p - centre) <= half * (1 + tol)), np.abs(p - centre).max()
    assert np.all(np.abs(np.asarray(tr.evaluate(t, 1))) <= 1.0 * (1 + tol))
    assert np.all(np.abs(np.asarray(tr.evaluate(t, 2))) <= 1.0 * (1 + tol))
    assert float(tr.status.max_violation.max()) <= tol
    # Some boxes are active: the paper's safety zone actually shapes the trajectory.
    assert np.sum(np.abs(p - centre) >= half * (1 - 1e-4)) >= 3


def test_corridor_matches_c_osqp_and_interior_point(team):
    st = Static(tuple([DT] * 30), qp.SmoothOptions(), qp.SolverOptions(), None, 1)
    pb = problem(st, team)
    ref = osqp_solve(pb, eps=1e-9, max_iter=100000, polish=True)
    assert ref.solved.all()
    j_ref = snap_cost_of(st.qp, coefficients(pb, ref.xi))
    # ADMM's polished solution is exact; the interior point stops within tol = 1e-3 (rows within
    # 1e-3 of their bounds, gap bound within 1e-3 of J/2).
    for solver, rtol in (("admm", 1e-4), ("ipm", 1e-3)):
        tr = qp.smooth(team, DT, solver=solver)
        assert bool(jnp.all(tr.status.converged)), solver
        j = snap_cost_of(st.qp, np.asarray(tr.coeffs))
        np.testing.assert_allclose(j, j_ref, rtol=rtol, err_msg=solver)
        t = np.linspace(0.0, 3.0, 301)
        ref_traj = qp.Trajectory(
            coeffs=jnp.asarray(coefficients(pb, ref.xi), jnp.float32),
            durations=tr.durations,
            status=tr.status,
        )
        atol = 10 * rtol * qp.SmoothOptions().half_length  # metres
        np.testing.assert_allclose(tr.evaluate(t), ref_traj.evaluate(t), atol=atol, err_msg=solver)
    # The benchmark's tight reference (a float64 interior point) agrees with C OSQP too.
    xs, res = ipm_solve(pb)
    assert res.max() < 1e-8
    np.testing.assert_allclose(snap_cost_of(st.qp, coefficients(pb, xs)), j_ref, rtol=1e-6)


def test_boxosqp_solver_agrees_with_admm(team):
    a = qp.smooth(team, DT)
    b = qp.smooth(team, DT, solver="boxosqp")
    assert bool(jnp.all(b.status.converged)) and not bool(jnp.any(b.status.fallback))
    t = np.linspace(0.0, 3.0, 121)
    np.testing.assert_allclose(a.evaluate(t), b.evaluate(t), atol=1e-4)


def test_infeasible_problem_stops_early_and_is_flagged(team):
    """A trajectory whose waypoints jump 1 m in one step cannot keep |a| <= 1 inside its boxes:
    the certificate stops it long before max_iter, the other trajectories of the batch still
    converge, and its fallback is the solver's least-violating point, never NaN."""
    jump = team[0].copy()
    jump[15:] += np.float32([1.0, 0.0])
    batch = np.stack([team[1], jump, team[2]])
    tr = qp.smooth(batch, DT, max_iter=1000)
    st = tr.status
    ok, bad = qp.Reason.CONVERGED, qp.Reason.INFEASIBLE
    assert np.asarray(st.reason).tolist() == [ok, bad, ok]
    assert bool(st.infeasible[1]) and bool(st.fallback[1]) and not bool(st.converged[1])
    assert not bool(st.feasible[1]) and float(st.max_violation[1]) > 0.1
    assert int(st.iterations[1]) < 1000  # stopped by the certificate
    assert bool(jnp.all(jnp.isfinite(tr.coeffs)))
    assert bool(st.converged[0]) and bool(st.converged[2]) and int(jnp.max(st.iterations)) < 1000


def test_fixed_row_violation_is_not_converged(team):
    """A start velocity above v_max violates a row the equalities fix: the QP cannot satisfy it,
    so the trajectory is neither converged nor feasible (reason FIXED_ROW)."""
    tr = qp.smooth(team[:1], DT, start_vel=np.array([1.5, 0.0]))
    st = tr.status
    assert int(st.reason[0]) == qp.Reason.FIXED_ROW
    assert not bool(st.converged[0]) and bool(st.fallback[0]) and not bool(st.feasible[0])
    np.testing.assert_allclose(tr.evaluate([0.0], 1)[0, 0], [1.5, 0.0], atol=1e-4)


def test_fallback_is_the_best_feasible_point_not_min_snap(team):
    """Capped at 5 interior-point steps without the crossover, no problem is certified: each
    returns the best feasible point its solver saw (robots 1 and 2), else the least violating one
    (robot 0), never the pinned minimal snap, which overshoots its boxes and bounds many times
    over."""
    tr = qp.smooth(team, DT, solver="ipm", ipm_max_iter=5, polish_max_active=0)
    ms = qp.smooth(team, DT, method="min_snap")
    opt = qp.smooth(team, DT)
    st = tr.status
    assert not bool(jnp.any(st.converged)) and bool(jnp.all(st.fallback))
    assert np.all(np.asarray(st.reason) == qp.Reason.MAX_ITER)
    assert np.asarray(st.feasible).tolist() == [False, True, True]
    assert float(jnp.max(st.max_violation)) < 0.1 < float(jnp.min(ms.status.max_violation))
    cq = Static(tuple([DT] * 30), qp.SmoothOptions(), qp.SolverOptions(), None, 1).qp
    j, j_opt = (snap_cost_of(cq, np.asarray(t.coeffs)) for t in (tr, opt))
    # Feasible points cost at least the optimum (to the tolerance) and far less than min_snap.
    assert np.all(j[1:] >= j_opt[1:] * (1 - 1e-3))
    assert np.all(j < snap_cost_of(cq, np.asarray(ms.coeffs)))


def test_gap_test_does_not_cancel_across_axes():
    """One two-axis problem (``min x^2/2`` per axis, one row each) whose signed duality-gap terms
    cancel: axis 0 violates its upper bound by 9e-4 (within tol), axis 1 keeps a slack of 9e-4
    with a non-zero dual. ``p(x) - d(y) = 0``, but the row-by-row bound is 0.0036 of J/2: not
    converged (axis 1 is 0.36 % above its optimum)."""
    g = jnp.ones((1, 1))
    lb = jnp.asarray([[[-10.0], [0.4991]]])  # [B=1, A=2, m=1]
    ub = jnp.asarray([[[-0.5009], [10.0]]])
    empty = jnp.zeros((1, 1, 0))
    rows = solvers.Rows(lb, ub, jnp.zeros((1, 1, 0, 2)), empty, empty.astype(bool))
    vr = solvers.virtual(rows)
    x = jnp.asarray([[[-0.5], [0.5]]])
    y = jnp.asarray([[0.5, -0.5]])  # x + A^T y = 0: dual feasible
    signed = float(jnp.sum(y * (jnp.where(y > 0, vr.hi, vr.lo) - solvers.values(g, rows, x))))
    assert abs(signed) < 1e-7  # the joint gap p(x) - d(y) is zero
    rp, rd, gap, done = solvers.criteria(g, rows, vr, x, y, jnp.zeros(1), 1e-3)
    assert float(rp[0]) <= 1e-3 and float(rd[0]) < 1e-7
    assert float(gap[0]) == pytest.approx(0.0036, rel=1e-3) and not bool(done[0])


def test_nonuniform_dt_stride_and_order_7():
    w = _path()
    dt = np.full(30, DT)
    dt[10:20] = 0.15  # a slower middle third
    opts = dict(stride=3, order=7, continuity=5)
    tr = qp.smooth(w, dt, **opts)
    assert bool(tr.status.converged) and tr.coeffs.shape == (10, 8, 2)
    np.testing.assert_allclose(float(tr.total_duration), dt.sum(), rtol=1e-6)
    ms = qp.smooth(w, dt, method="min_snap", **opts)
    kept = np.concatenate([[0.0], np.cumsum(dt)])[::3]
    np.testing.assert_allclose(ms.evaluate(kept), w[::3], atol=3e-5)
    for d in range(6):
        left, right = _joint_limits(tr, d)
        np.testing.assert_allclose(left, right, atol=1e-4 * max(1.0, np.abs(left).max()))
    # The boxes follow the full-resolution polyline, not only the kept joints.
    t = np.arange(0, 71) * 0.05
    centre = np.stack(
        [np.interp(t, np.concatenate([[0.0], np.cumsum(dt)]), w[:, a]) for a in range(2)], -1
    )
    assert np.all(np.abs(np.asarray(tr.evaluate(t)) - centre) <= 0.1 * (1 + 1e-4))


# ----------------------------------------------------------------------------- metrics


def test_metrics_hand_computed():
    p = jnp.array([[0.0, 0.0], [1.0, 0.0], [1.0, 1.0], [1.0, 2.0]])
    assert float(qp.cost_comfort(p)) == pytest.approx(2.0)  # (-1, 1) then (0, 0)
    assert float(qp.cost_smooth(p)) == pytest.approx(-1.0)  # cos 0 then cos 1
    assert float(qp.cost_energy(p, 0.5)) == pytest.approx(32.0)  # a = (-4, 4), (0, 0)
    assert float(qp.path_length(p)) == pytest.approx(3.0)
    rest = jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0]])
    assert float(qp.cost_smooth(rest)) == 0.0  # a zero step is skipped


def test_trajectory_metrics_sample_every_r(team):
    tr = qp.smooth(team[:, ::2], 2 * DT, method="polyline")  # waypoints every 0.2 s
    m = qp.trajectory_metrics(tr)  # sampled every 0.05 s: 4 points per segment
    assert m["path_length"].shape == (3,)
    np.testing.assert_allclose(m["path_length"], qp.path_length(team[:, ::2]), rtol=1e-5)
    pts = tr.evaluate(np.arange(61) * 0.05)
    np.testing.assert_allclose(m["cost_comfort"], qp.cost_comfort(pts), rtol=1e-5)


def test_min_pairwise_distance_continuous_vs_waypoints():
    t = np.arange(11) * DT  # two robots at 2 m/s on crossing lines, B 0.1 s behind A
    a = np.stack([-1.0 + 2 * t, 0 * t], -1)
    b = np.stack([0 * t, -1.2 + 2 * t], -1)
    w = jnp.asarray(np.stack([a, b]), jnp.float32)
    team_traj = qp.smooth(w, DT, method="polyline")
    assert float(qp.min_pairwise_distance(w)) == pytest.approx(0.2, abs=1e-6)
    cont = float(qp.min_pairwise_distance(team_traj))
    assert cont == pytest.approx(0.2 / math.sqrt(2), abs=1e-5)  # at t = 0.55 s, between waypoints
    assert float(qp.min_pairwise_distance(w[:1])) == math.inf


# ----------------------------------------------------------------------------- batching, jit


def test_batched_equals_unbatched(team):
    scenes = np.stack([team, team[:, ::-1]])  # [2, 3, 31, 2]: two scenes of three robots
    for method in qp.METHODS:
        tr = qp.smooth(scenes, DT, method=method)
        assert tr.coeffs.shape[:2] == (2, 3) and tr.status.converged.shape == (2, 3)
        for i in range(2):
            one = qp.smooth(scenes[i], DT, method=method)
            np.testing.assert_allclose(tr.coeffs[i], one.coeffs, atol=2e-5, err_msg=method)
            np.testing.assert_array_equal(tr.status.iterations[i], one.status.iterations)
    single = qp.smooth(team[1], DT)
    np.testing.assert_allclose(qp.smooth(team, DT).coeffs[1], single.coeffs, atol=2e-5)


def test_jit_vmap_pass_through(team):
    f = jax.jit(lambda w: qp.smooth(w, DT, method="min_snap"))
    tr = f(team)
    assert isinstance(tr, qp.Trajectory) and tr.method == "min_snap"
    np.testing.assert_allclose(tr.coeffs, qp.smooth(team, DT, method="min_snap").coeffs, atol=1e-6)
    direct = qp.smooth(team, DT)
    vm = jax.vmap(lambda w: qp.smooth(w, DT).coeffs)(team)  # the while-loop solver under vmap
    np.testing.assert_allclose(vm, direct.coeffs, atol=2e-5)
    pos = jax.vmap(lambda tr: tr.evaluate(jnp.array([0.0, 1.0])))(direct)
    np.testing.assert_allclose(pos, direct.evaluate([0.0, 1.0]), atol=1e-6)


def test_compiles_once_per_shape(team):
    from qp.api import _smooth_core

    before = _smooth_core._cache_size()
    qp.smooth(team, DT).coeffs.block_until_ready()  # compiles at most once (cached if run before)
    mid = _smooth_core._cache_size()
    qp.smooth(team + 0.01, DT).coeffs.block_until_ready()
    qp.smooth(np.asarray(team[::-1]), DT).coeffs.block_until_ready()
    assert mid - before <= 1 and _smooth_core._cache_size() == mid


# ----------------------------------------------------------------------------- bad input


@pytest.mark.parametrize(
    "kwargs,name",
    [
        (dict(waypoints=np.zeros((1, 2))), "waypoints"),
        (dict(waypoints=np.zeros((5, 3))), "waypoints"),
        (dict(waypoints=np.array([[0.0, 0.0], [np.nan, 1.0], [1.0, 1.0]])), "waypoints"),
        (dict(dt=0.0), "dt"),
        (dict(dt=-0.1), "dt"),
        (dict(dt=np.inf), "dt"),
        (dict(dt=np.array([0.1, 0.1])), "dt"),
        (dict(half_length=0.0), "half_length"),
        (dict(half_width=-0.1), "half_width"),
        (dict(order=4), "order"),
        (dict(order=8), "order"),
        (dict(continuity=5), "continuity"),
        (dict(continuity=2), "continuity"),
        (dict(sample_interval=0.0), "sample_interval"),
        (dict(method="bezier"), "method"),
        (dict(start_vel=np.array([np.nan, 0.0])), "start_vel"),
        (dict(solver="cvxpy"), "solver"),
        (dict(not_an_option=1), "not_an_option"),
        (dict(polish_max_active=-1), "polish_max_active"),
        (dict(max_neighbors=0), "max_neighbors"),
    ],
)
def test_bad_input_raises_value_error_naming_it(kwargs, name):
    args = dict(waypoints=_path(n=5), dt=DT)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        qp.smooth(args.pop("waypoints"), args.pop("dt"), **args)


def test_bad_derivative_and_traced_dt():
    tr = qp.smooth(_path(n=5), DT, method="min_snap")
    with pytest.raises(ValueError, match="derivative"):
        tr.evaluate([0.0], derivative=6)
    with pytest.raises(ValueError, match="dt"):
        jax.jit(lambda d: qp.smooth(_path(n=5), d).coeffs)(0.1)


@pytest.mark.slow
@pytest.mark.timeout(300)
def test_large_batch_does_not_hang(team):
    """Batch 256 (512 QPs): jaxlib's batched LAPACK kernels deadlocked here on 2 cores when two ran
    concurrently; the polish and the gradient use plain XLA ops instead (qp.solvers._active_qr).
    The interior point factors with LAPACK's batched Cholesky (the banded system's blocks,
    qp.banded): 128 lone robots with the world's rows (no separation rows, 64 problems x 2 axes
    = 128 problems per group) finish too."""
    w = np.resize(team, (256,) + team.shape[1:])
    tr = qp.smooth(w, DT)
    assert bool(jnp.all(tr.status.converged))
    tw = qp.smooth(w[:128, None], DT, world=EnvParams(arena_half_size=5.0))  # [128, 1, 31, 2]
    assert bool(jnp.all(jnp.isfinite(tw.coeffs))) and float(jnp.mean(tw.status.converged)) > 0.9
    g = jax.grad(lambda x: jnp.sum(qp.smooth(x, DT).evaluate(jnp.array([1.0, 2.0])) ** 2))(
        jnp.asarray(w[:128])
    )
    assert bool(jnp.all(jnp.isfinite(g)))


@pytest.mark.parametrize("n", [1, 28, 61, 196])
def test_dense_cholesky_solve_matches_numpy(n):
    """``qp.dense``: the factor, its diagonal blocks' inverses (padded to whole blocks) and the
    solve agree with NumPy's float64 solve on well-conditioned SPD batches of any size."""
    from qp import dense

    rng = np.random.default_rng(n)
    a = rng.normal(size=(3, n, n))
    a = a @ np.swapaxes(a, 1, 2) / n + np.eye(n)  # eigenvalues >= 1, as the Newton matrices
    r = rng.normal(size=(3, n))
    f = jax.jit(dense.cholesky)(jnp.asarray(a, jnp.float32))
    x = jax.jit(lambda lo, inv, r: dense.solve(dense.Factor(lo, inv, n), r))(
        f.lower, f.inv_diag, jnp.asarray(r, jnp.float32)
    )
    np.testing.assert_allclose(np.asarray(x), np.linalg.solve(a, r[..., None])[..., 0], atol=1e-4)
    blocks = np.asarray(f.lower).reshape(3, -1, dense.BLOCK, f.inv_diag.shape[1], dense.BLOCK)
    for j in range(f.inv_diag.shape[1]):
        np.testing.assert_allclose(
            np.asarray(f.inv_diag[:, j]) @ blocks[:, j, :, j], np.broadcast_to(
                np.eye(dense.BLOCK), (3, dense.BLOCK, dense.BLOCK)), atol=1e-4)  # fmt: skip
