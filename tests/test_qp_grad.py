"""Gradients through the back-end: ``jax.grad`` against central finite differences.

Finite differences of a QP solution map need a tight solve, so these checks run in float64 (a
local ``jax.enable_x64`` context, never global). The corridor gradient is the implicit derivative
on the solver's active set (``qp.corridor.solve_qp``); jaxopt's own implicit differentiation is
checked here too, to pin down why it is wrong at its defaults.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import qp
from qp.corridor import Static, build_corridor_qp, solve_qp
from qp.reference import corridor_data

DT = 0.1
TIGHT = dict(tol=1e-10, max_iter=20000)
# Robot 0 of the scripted front-end's `crossing` rollout, every 5th waypoint (0.5 s apart).
CROSSING_ROBOT0 = np.array(
    [
        [-0.7, -0.5], [-0.5915, -0.3977], [-0.414, -0.2696], [-0.2315, -0.1407],
        [-0.2082, 0.0178], [-0.1217, 0.2075], [0.0509, 0.3491], [0.2444, 0.3996],
        [0.4429, 0.447], [0.5859, 0.4765], [0.6494, 0.4896],
    ]
)  # fmt: skip


def _path(n: int = 31, seed: int = 0, amp: float = 0.08) -> np.ndarray:
    rng = np.random.default_rng(seed)
    tau = np.linspace(0.0, 1.0, n)
    step = 3 * tau**2 - 2 * tau**3
    base = np.stack([0.8 * step, 0.3 * step + 0.1 * np.sin(4 * tau)], -1)
    zig = rng.uniform(-amp, amp, (n, 2))
    zig[0] = zig[-1] = 0.0
    return base + zig


def _cost_fn(method: str, **opts):
    t = jnp.linspace(0.0, 3.0, 41)
    weights = jnp.asarray(np.random.default_rng(1).normal(size=(41, 2)))

    def cost(w):
        tr = qp.smooth(w, DT, method=method, **opts)
        return jnp.sum(tr.evaluate(t) * weights) + 0.1 * jnp.sum(tr.evaluate(t, 2) ** 2)

    return cost


def _central_fd(f, w: jax.Array, eps: float, coords: list[tuple[int, int]]) -> np.ndarray:
    """Central differences of ``f`` at ``w`` along the given ``(waypoint, axis)`` coordinates."""
    out = np.zeros(len(coords))
    for n, idx in enumerate(coords):
        e = jnp.zeros_like(w).at[idx].set(eps)
        out[n] = (float(f(w + e)) - float(f(w - e))) / (2 * eps)
    return out


def _coords(g: np.ndarray, k: int = 8, seed: int = 0) -> list[tuple[int, int]]:
    """The ``k`` largest gradient entries plus ``k`` random others (zeros are checked too)."""
    order = np.argsort(-np.abs(g).ravel())
    rest = np.random.default_rng(seed).choice(order[k:], k, replace=False)
    return [tuple(int(i) for i in np.unravel_index(j, g.shape)) for j in [*order[:k], *rest]]


def _num_active(tr: qp.Trajectory, w: np.ndarray) -> int:
    """Sample rows on their bound (to 1e-7 relative) for one trajectory."""
    cq = build_corridor_qp(tuple([DT] * (w.shape[0] - 1)), qp.SmoothOptions())
    x = np.asarray(tr.coeffs, np.float64).transpose(2, 0, 1).reshape(2, -1)
    data = np.concatenate([w, np.zeros((4, 2))], 0)
    vals = x @ cq.eval_rows.T
    centre = data.T @ cq.center_map.T
    return int(np.sum(np.abs(vals - centre) >= cq.half * (1 - 1e-7)))


def test_corridor_grad_matches_finite_differences_with_active_boxes():
    with jax.enable_x64(True):
        w = jnp.asarray(_path(), jnp.float64)
        tr = qp.smooth(w, DT, **TIGHT)
        assert bool(tr.status.converged) and not bool(tr.status.fallback)
        assert _num_active(tr, np.asarray(w)) >= 2  # the corridor shapes the solution
        cost = _cost_fn("min_snap_corridor", **TIGHT)
        g = np.asarray(jax.grad(cost)(w))
        coords = _coords(g)
        fd = _central_fd(jax.jit(cost), w, 1e-6, coords)
        gc = np.array([g[c] for c in coords])
        rel = np.abs(gc - fd).max() / np.abs(fd).max()
        n_act = _num_active(tr, np.asarray(w))
        print(f"corridor grad vs central FD (float64, {n_act} active rows): {rel:.1e}")
        assert rel < 1e-3, rel
        assert np.count_nonzero(np.abs(g[1:-1]) > 1e-6) >= 2  # interior waypoints matter


def test_min_snap_grad_matches_finite_differences():
    with jax.enable_x64(True):
        w = jnp.asarray(_path(n=9), jnp.float64)
        cost = _cost_fn("min_snap")
        g = np.asarray(jax.grad(cost)(w))
        coords = _coords(g, k=4)
        fd = _central_fd(jax.jit(cost), w, 1e-6, coords)
        gc = np.array([g[c] for c in coords])
        assert np.abs(gc - fd).max() / np.abs(fd).max() < 1e-6


def test_float32_corridor_grad_close_to_float64():
    w64 = _path()
    cost = _cost_fn("min_snap_corridor")
    g32 = np.asarray(jax.grad(cost)(jnp.asarray(w64, jnp.float32)))
    with jax.enable_x64(True):
        g64 = np.asarray(jax.grad(_cost_fn("min_snap_corridor", **TIGHT))(jnp.asarray(w64)))
    rel = np.abs(g32 - g64).max() / np.abs(g64).max()
    print(f"corridor grad float32 vs float64: {rel:.1e}")
    assert rel < 1e-2


@pytest.mark.slow
def test_jaxopt_implicit_gradient_is_wrong_only_through_its_linear_solve():
    """jaxopt's BoxOSQP implicit gradient differentiates the right KKT system, but solves it with
    normal-equation CG (``solve_normal_cg``, the default ``implicit_diff_solve``): on this
    non-symmetric, ill-conditioned system (condition number ~1e5, squared by the normal equations)
    CG stops far from the solution, whatever the forward tolerance (here a tight 1e-6). The same
    KKT system solved exactly (dense LU) matches our active-set gradient, which matches finite
    differences."""
    from jax.flatten_util import ravel_pytree
    from jaxopt import BoxOSQP

    with jax.enable_x64(True):
        opts = qp.SmoothOptions(**TIGHT, half_length=0.05, half_width=0.05)
        steps = tuple([0.5] * 10)
        st = Static(steps, opts)
        cq = st.qp
        w = CROSSING_ROBOT0
        data = np.concatenate([w, np.zeros((4, 2))], 0)[None]
        _, lo, up, xi0 = (jnp.asarray(a) for a in corridor_data(cq, data))
        nz = cq.num_vars
        weights = jnp.asarray(np.random.default_rng(2).normal(size=nz))

        def ours(up):
            r = solve_qp(st, jnp.zeros((2, nz)), lo, up, xi0, jnp.zeros(2))
            return jnp.sum(r.x[0] * weights)

        g_ours = np.asarray(jax.grad(ours)(up))[0]
        r = solve_qp(st, jnp.zeros((2, nz)), lo, up, xi0, jnp.zeros(2))
        assert int(jnp.sum((r.w[0] >= up[0]) & (r.y[0] > 0))) >= 1  # an active upper bound
        i = int(np.argmax(np.abs(g_ours)))
        e = jnp.zeros_like(up).at[0, i].set(1e-6)
        fd = (float(ours(up + e)) - float(ours(up - e))) / 2e-6
        assert abs(fd - g_ours[i]) < 1e-4 * abs(g_ours[i])

        def dense_solve(matvec, b, **kw):
            flat, unravel = ravel_pytree(b)
            mat = jax.jacfwd(lambda v: ravel_pytree(matvec(unravel(v)))[0])(jnp.zeros_like(flat))
            return unravel(jnp.linalg.solve(mat, flat))

        g = jnp.asarray(cq.g)

        def jaxopt_cost(u_row, solve):
            solver = BoxOSQP(tol=1e-6, maxiter=20000, implicit_diff_solve=solve, jit=True)
            sol = solver.run(
                None,
                params_obj=(jnp.eye(nz), jnp.zeros(nz)),
                params_eq=g,
                params_ineq=(lo[0], u_row),
            ).params
            return jnp.sum(sol.primal[0] * weights)

        g_default = np.asarray(jax.grad(jaxopt_cost)(up[0], None))
        g_exact = np.asarray(jax.grad(jaxopt_cost)(up[0], dense_solve))
        err = lambda a: np.abs(a - g_ours).max() / np.abs(g_ours).max()
        print(f"jaxopt implicit grad: default {err(g_default):.1e}, exact solve {err(g_exact):.1e}")
        assert err(g_default) > 0.05, err(g_default)  # the reported bug: far off
        assert err(g_exact) < 1e-3, err(g_exact)  # same KKT system, exact solve: right
