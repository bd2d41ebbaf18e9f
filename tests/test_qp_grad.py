"""Gradients through the back-end: ``jax.grad`` against central finite differences.

Finite differences of a QP solution map need a tight solve, so these checks run in float64 (a
local ``jax.enable_x64`` context, never global). The corridor gradient is the implicit derivative
on the solver's active set (``qp.corridor.solve_qp``), whichever solver found the solution; with
separation rows it also flows through their normals to the other robots' waypoints.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configs import OPTIMIZED

import qp
from envs import EnvParams
from qp.corridor import Static

DT = 0.1
TIGHT = dict(tol=1e-10, max_iter=20000)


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
    """Central differences of ``f`` at ``w`` along the given ``(waypoint, axis)`` coordinates
    (``f`` unjitted reuses ``qp.smooth``'s compiled solve; a jitted ``f`` compiles once more)."""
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
    """Box rows on their bound (to 1e-7 relative) for one trajectory."""
    st = Static(tuple([DT] * (w.shape[0] - 1)), qp.SmoothOptions(), qp.SolverOptions(), None, 1)
    rs = st.qp.rows
    box = rs.kind == 0
    x = np.asarray(tr.coeffs, np.float64).transpose(2, 0, 1).reshape(2, -1)
    data = np.concatenate([w, np.zeros((4, 2))], 0)
    vals = x @ rs.eval[box].T
    centre = data.T @ rs.center[box].T
    return int(np.sum(np.abs(vals - centre) >= rs.half[:, box] * (1 - 1e-7)))


def test_corridor_grad_matches_finite_differences_with_active_boxes():
    with jax.enable_x64(True):
        w = jnp.asarray(_path(), jnp.float64)
        tr = qp.smooth(w, DT, **TIGHT)
        assert bool(tr.status.converged) and not bool(tr.status.fallback)
        assert _num_active(tr, np.asarray(w)) >= 2  # the corridor shapes the solution
        cost = _cost_fn("min_snap_corridor", **TIGHT)
        g = np.asarray(jax.grad(cost)(w))
        coords = _coords(g)
        fd = _central_fd(cost, w, 1e-6, coords)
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
        fd = _central_fd(cost, w, 1e-6, coords)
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


def _fd_check(cost, w, g: np.ndarray, coords, eps: float = 1e-6) -> float:
    """Largest error of the gradient ``g`` of ``cost`` at ``w`` at ``coords``, relative to the
    largest finite difference (``cost`` compiled once at XLA's default optimization level: its
    many solves run faster than at the test session's level 0)."""
    fd = _central_fd(jax.jit(cost, compiler_options=OPTIMIZED), w, eps, coords)
    gc = np.array([g[c] for c in coords])
    return float(np.abs(gc - fd).max() / np.abs(fd).max())


@pytest.mark.slow
def test_boxosqp_grad_matches_finite_differences():
    """BoxOSQP's solution, differentiated on its active set (not jaxopt's implicit diff)."""
    with jax.enable_x64(True):
        w = jnp.asarray(_path(), jnp.float64)
        opts = dict(solver="boxosqp", tol=1e-10, max_iter=20000)
        tr = qp.smooth(w, DT, **opts)
        assert bool(tr.status.converged) and _num_active(tr, np.asarray(w)) >= 2
        cost = _cost_fn("min_snap_corridor", **opts)
        g = np.asarray(jax.grad(cost)(w))
        rel = _fd_check(cost, w, g, _coords(g, k=4))
        print(f"BoxOSQP grad vs central FD (float64): {rel:.1e}")
        assert rel < 1e-3, rel


def _swerve_team() -> np.ndarray:
    """Robot 1 swerves around robot 0, keeping 0.32 m (see tests/test_qp_world.py)."""
    tau = np.linspace(0.0, 1.0, 31)
    s = 3 * tau**2 - 2 * tau**3
    a = np.stack([-0.25 + 0.5 * s, 0.0 * s], -1)
    b = np.stack([0.2 + 0.0 * s, -0.25 + 0.5 * s], -1)
    r = b - a
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    b = b + r / d * np.maximum(0.0, 0.32 - d)
    c = np.stack([0.7 + 0.0 * s, -0.7 + 0.3 * s], -1)
    return np.stack([a, b, c])


@pytest.mark.slow
def test_grad_with_separation_rows_active_matches_finite_differences():
    """World rows with a binding separation row: ``jax.grad`` of a cost of robot 1's trajectory
    with respect to every waypoint of the team, robot 0's included (they move robot 1's
    separation rows), against central differences of the re-solved QP."""
    with jax.enable_x64(True):
        w = jnp.asarray(_swerve_team(), jnp.float64)
        opts = dict(world=EnvParams(), tol=1e-12, ipm_max_iter=80)
        t = jnp.linspace(0.0, 3.0, 31)
        weights = jnp.asarray(np.random.default_rng(3).normal(size=(31, 2)))

        def cost(x):
            tr = qp.smooth(x, DT, **opts)
            return jnp.sum(tr.evaluate(t)[1] * weights)

        tr = qp.smooth(w, DT, **opts)
        assert bool(jnp.all(tr.status.converged)) and bool(tr.status.separation_active[1])
        g = np.asarray(jax.grad(cost)(w))
        assert np.abs(g[0]).max() > 1e-3 * np.abs(g).max()  # robot 0's waypoints matter
        coords = _coords(g, k=4)
        coords += [(0, *np.unravel_index(np.argmax(np.abs(g[0])), g[0].shape))]
        rel = _fd_check(cost, w, g, coords, eps=1e-6)
        print(f"separation grad vs central FD (float64): {rel:.1e}")
        assert rel < 1e-3, rel
