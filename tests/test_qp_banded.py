"""The interior point's banded Newton system (qp.banded): its B-spline basis, its solve against the
dense one, and the float64 interior point it runs inside float32 programs."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from scipy.interpolate import BSpline
from test_qp_world import bang_team, swerve_team

import qp
from envs import EnvParams
from qp import banded, solvers
from qp.corridor import Static

DT = 0.1


def _scenes() -> np.ndarray:
    """``[4, 3, 31, 2]``: the swerving team (a separation row binds) and the bang-bang team (the
    world's action rows saturate) of ``test_qp_world``, each also shifted by 5 cm."""
    base = np.stack([swerve_team(), bang_team()])
    return np.concatenate([base, base + np.float32([0.05, -0.05])]).astype(np.float32)


def test_bspline_design_matches_scipy():
    knots = np.concatenate([[0.0] * 6, np.repeat([0.1, 0.25, 0.3], 2), [0.5] * 6])
    x = np.linspace(0.0, 0.5, 41)[:-1] + 1e-3
    ref = BSpline.design_matrix(x, knots, 5).toarray()
    np.testing.assert_allclose(banded.bspline_design(x, knots, 5), ref, atol=1e-12)


def _structures():
    out = []
    for order in (5, 6, 7):
        for continuity in range(3, order):
            out.append((order, continuity, 1))
    out.append((5, 3, 2))
    return out


@pytest.mark.parametrize(("order", "continuity", "stride"), _structures())
def test_banded_newton_solve_equals_the_dense_one(order, continuity, stride):
    """For every supported order and continuity (and joints every 2 waypoints), in float64 with
    row weights from 1e-6 to 1e7 and separation rows coupling the axes: ``T^-1 Q^-1 T^-T r``
    equals ``(I + A^T W A)^-1 r`` from the dense matrix, to 1e-6 relative."""
    opts = qp.SmoothOptions(order=order, continuity=continuity, stride=stride)
    st = Static(tuple([DT] * 24), opts, qp.SolverOptions(), qp.WorldModel(), 3)
    cq, band = st.qp, st.band
    m, j, nz = cq.num_rows, cq.num_pos, cq.num_vars
    rng = np.random.default_rng(order * 10 + continuity + stride)
    b, ll = 3, 2
    with jax.enable_x64(True):
        normal = rng.normal(size=(b, j, ll, 2))
        normal /= np.linalg.norm(normal, axis=-1, keepdims=True)
        rows = solvers.Rows(
            lb=jnp.zeros((b, 2, m)), ub=jnp.ones((b, 2, m)), normal=jnp.asarray(normal),
            sep_lb=jnp.zeros((b, j, ll)), valid=jnp.ones((b, j, ll), bool),
        )  # fmt: skip
        omega = jnp.asarray(10.0 ** rng.uniform(-6, 7, size=(b, 2 * m + j * ll)))
        rhs = jnp.asarray(rng.normal(size=(b, 2, nz)))
        g = jnp.asarray(cq.g)
        k_mat = np.asarray(solvers._newton_matrix(g, rows, omega, joint=True))
        ref = np.linalg.solve(k_mat, np.asarray(rhs).reshape(b, -1, 1))[..., 0].reshape(b, 2, nz)
        newton = solvers._banded_newton(band, joint=True)
        got = np.asarray(jax.jit(lambda r, w, x: newton.solve(newton.factor(r, w), x))(
            rows, omega, rhs))  # fmt: skip
    scale = np.abs(ref).max(axis=(1, 2), keepdims=True)
    np.testing.assert_allclose(got / scale, ref / scale, atol=1e-6)


def test_banded_interior_point_agrees_with_the_dense_one_and_stays_float32():
    """Default float32 program: the banded interior point (float64 inside) returns float32, leaves
    x64 off, certifies every robot, and its plans match the dense interior point run in float64
    (the same problem) within the solver's tolerance; under an outer ``jit`` it gives the same
    plans."""
    w = swerve_team()
    world = EnvParams()
    a = qp.smooth(w, DT, world=world)
    assert a.coeffs.dtype == jnp.float32 and not jax.config.jax_enable_x64
    assert bool(jnp.all(a.status.converged)) and bool(jnp.any(a.status.separation_active))
    with jax.enable_x64(True):
        ref = qp.smooth(jnp.asarray(w, jnp.float64), DT, world=world, ipm_linear="dense")
        ref_c = np.asarray(ref.coeffs)
    assert bool(jnp.all(ref.status.converged))
    t = np.linspace(0.0, 3.0, 151)
    pos = lambda c: np.asarray(  # noqa: E731
        qp.Trajectory(jnp.asarray(c, jnp.float32), a.durations, a.status).evaluate(t)
    )
    tol = 10 * qp.SolverOptions().tol * qp.SmoothOptions().half_length  # metres
    np.testing.assert_allclose(pos(a.coeffs), pos(ref_c), atol=tol)
    jitted = jax.jit(lambda x: qp.smooth(x, DT, world=world).coeffs)(jnp.asarray(w))
    np.testing.assert_allclose(np.asarray(jitted), np.asarray(a.coeffs), atol=1e-5)


def test_banded_interior_point_converges_where_the_dense_float32_one_does():
    """With the world's rows (binding separation, saturated actions), the banded system
    certifies every trajectory, at least as many as the dense float32 factorization."""
    w = _scenes()
    world = EnvParams()
    conv = {
        lin: int(jnp.sum(qp.smooth(w, DT, world=world, ipm_linear=lin).status.converged))
        for lin in ("banded", "dense")
    }
    assert conv["banded"] >= conv["dense"] and conv["banded"] == w.shape[0] * w.shape[1], conv


def test_ipm_linear_option_is_checked():
    with pytest.raises(ValueError, match="ipm_linear"):
        qp.SolverOptions(ipm_linear="sparse").validate()
