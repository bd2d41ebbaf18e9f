"""Reference solvers for the back-end's tests and benchmark: C OSQP and a float64 interior point.

``osqp`` is a test/benchmark dependency (the ``dev`` extra), imported lazily. Everything here is
numpy float64 and runs in a Python loop, one problem at a time, on exactly the problem the JAX
solvers see: the scaled reduced QP of ``qp.corridor`` with its virtual rows (``qp.solvers``),
built by ``problem``.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time

import jax
import jax.numpy as jnp
import numpy as np

from qp import corridor, solvers

__all__ = ["Problem", "coefficients", "ipm_solve", "osqp_solve", "problem", "snap_cost_of"]


@dataclasses.dataclass
class Problem:
    """The QPs of a batch of trajectories, in float64: one per trajectory (both axes) with
    separation rows, else one per axis."""

    st: corridor.Static
    g: np.ndarray  # [m, nz]
    rows: solvers.Rows  # numpy leaves, batch [P] problems
    lo: np.ndarray  # [P, U] virtual rows
    hi: np.ndarray  # [P, U]
    d: np.ndarray  # [B, 2, D] relative data
    offset: np.ndarray  # [B, 2]
    x0: np.ndarray  # [P, A, nz] warm start (pinned min snap)

    @property
    def num(self) -> int:
        return self.lo.shape[0]

    def matrix(self, i: int) -> np.ndarray:
        """The explicit virtual matrix of problem ``i``, ``[U, A nz]``."""
        return np.asarray(
            solvers.explicit_matrix(jnp.asarray(self.g), jnp.asarray(self.rows.normal[i]))
        )


def problem(st: corridor.Static, waypoints: np.ndarray, extra: np.ndarray | None = None) -> Problem:
    """The problems ``qp.smooth`` solves for ``waypoints [..., P, 2]`` (teams on axis -3 when
    ``st.team > 1``), boundary states ``extra [..., 4, 2]`` (default zero)."""
    w = np.asarray(waypoints, np.float64)
    p_n = w.shape[-2]
    flat = w.reshape(-1, p_n, 2)
    b = flat.shape[0]
    extra = np.zeros((b, 4, 2)) if extra is None else np.asarray(extra, np.float64).reshape(b, 4, 2)
    data = np.concatenate([flat, extra], 1)
    offset = data[:, 0]
    rel = data.copy()
    rel[:, :p_n] -= offset[:, None]
    d = np.swapaxes(rel, -1, -2)
    team = w.reshape(-1, st.team, p_n, 2) if st.team > 1 else None
    with jax.enable_x64(True):
        rows, _, _ = corridor._rows(
            st, jnp.asarray(d), jnp.asarray(offset), None if team is None else jnp.asarray(team)
        )
        rows = jax.tree.map(np.asarray, rows)
    cq = st.qp
    x0 = np.einsum("nd,bad->ban", cq.xi0_map, d)
    if st.neighbors == 0:  # one problem per axis
        m, j = cq.num_rows, cq.num_pos
        rows = solvers.Rows(
            rows.lb.reshape(2 * b, 1, m), rows.ub.reshape(2 * b, 1, m),
            np.zeros((2 * b, j, 0, 1)), np.zeros((2 * b, j, 0)), np.zeros((2 * b, j, 0), bool),
        )  # fmt: skip
        x0 = x0.reshape(2 * b, 1, -1)
    with jax.enable_x64(True):
        vr = solvers.virtual(jax.tree.map(jnp.asarray, rows))
    return Problem(st, cq.g, rows, np.asarray(vr.lo), np.asarray(vr.hi), d, offset, x0)


def coefficients(pb: Problem, xi: np.ndarray) -> np.ndarray:
    """Polynomial coefficients ``[B, K, n+1, 2]`` of the solutions ``xi`` (``[P, A nz]``)."""
    cq = pb.st.qp
    b = pb.d.shape[0]
    xi = np.asarray(xi, np.float64).reshape(b, 2, -1)
    x = np.einsum("cd,bad->bac", cq.x_map, pb.d) + np.einsum("cn,ban->bac", cq.x_xi, xi)
    c = x.reshape(b, 2, -1, cq.order + 1).transpose(0, 2, 3, 1)
    c[:, :, 0, :] += pb.offset[:, None, :]
    return c


@dataclasses.dataclass
class OsqpResult:
    xi: np.ndarray  # [P, A nz]
    iterations: np.ndarray  # [P]
    solved: np.ndarray  # [P] bool, OSQP status 'solved'
    seconds: float  # wall time of the solve loop (setup included where the matrix changes)


def osqp_solve(
    pb: Problem, eps: float = 1e-3, max_iter: int = 4000, polish: bool = False, **settings
) -> OsqpResult:
    """Solves every problem with C OSQP, as a C user would: without separation rows one solver
    set up once (the matrix is shared) then ``update(l=, u=)`` and a warm start (the pinned
    minimal snap) per problem; with them the matrix changes per problem, so ``update(Ax=)`` on one
    solver whose sparsity pattern holds every entry. ``eps`` is both ``eps_abs`` and ``eps_rel``.
    """
    import osqp
    import scipy.sparse as sp

    n = pb.x0.shape[1] * pb.x0.shape[2]
    shared = pb.rows.normal.shape[2] == 0

    def csc(a):  # every entry explicit, so the pattern is the same for every problem
        r, c = np.indices(a.shape)
        return sp.csc_matrix((a.ravel(), (r.ravel(), c.ravel())), shape=a.shape)

    solver = osqp.OSQP()
    a0 = csc(pb.matrix(0))
    solver.setup(
        P=sp.identity(n, format="csc"), q=np.zeros(n), A=a0, l=pb.lo[0], u=pb.hi[0],
        eps_abs=eps, eps_rel=eps, max_iter=max_iter, polishing=polish, verbose=False, **settings,
    )  # fmt: skip
    xs = np.zeros((pb.num, n))
    iters = np.zeros(pb.num, int)
    ok = np.zeros(pb.num, bool)
    with _quiet_stdout() if polish else contextlib.nullcontext():  # polish prints from C
        t0 = time.perf_counter()
        for i in range(pb.num):
            if not shared and i:
                solver.update(Ax=csc(pb.matrix(i)).data)
            solver.update(l=pb.lo[i], u=pb.hi[i])
            solver.warm_start(x=pb.x0[i].ravel(), y=np.zeros(pb.lo.shape[1]))
            res = solver.solve(raise_error=False)
            xs[i] = res.x
            iters[i] = res.info.iter
            ok[i] = res.info.status == "solved"
        seconds = time.perf_counter() - t0
    return OsqpResult(xi=xs, iterations=iters, solved=ok, seconds=seconds)


@contextlib.contextmanager
def _quiet_stdout():
    """Silences file descriptor 1 (OSQP's C code prints polishing notes despite verbose=False)."""
    sys.stdout.flush()
    saved = os.dup(1)
    try:
        with open(os.devnull, "w") as null:
            os.dup2(null.fileno(), 1)
            yield
    finally:
        os.dup2(saved, 1)
        os.close(saved)


def snap_cost_of(cq: corridor.CorridorQP, coeffs: np.ndarray) -> np.ndarray:
    """``J = sum_axes x^T H x`` of coefficients ``[B, K, n+1, 2]``: ``[B]`` (float64)."""
    c = np.asarray(coeffs, np.float64)
    x = c.transpose(0, 3, 1, 2).reshape(c.shape[0], 2, -1)
    return np.einsum("bac,cd,bad->b", x, cq.hessian, x)


def ipm_solve(pb: Problem, iters: int = 100, tol: float = 1e-9) -> tuple[np.ndarray, np.ndarray]:
    """Mehrotra predictor-corrector interior point for ``min |x|^2/2 s.t. lo <= A x <= hi``, one
    problem at a time in dense float64 numpy: an independent, tight reference (20-40 Newton steps
    to 1e-9). Returns ``xi [P, A nz]`` and the largest final KKT residual per problem ``[P]``;
    a problem without a feasible point stops where its Newton matrix leaves float64's range
    (``inf`` residual)."""
    out = np.zeros((pb.num, pb.x0.shape[1] * pb.x0.shape[2]))
    res = np.zeros(pb.num)
    for i in range(pb.num):
        a = pb.matrix(i)
        keep_hi = pb.hi[i] < 0.5 * solvers.FREE
        keep_lo = pb.lo[i] > -0.5 * solvers.FREE
        cm = np.concatenate([a[keep_hi], -a[keep_lo]], 0)  # C x <= h
        h = np.concatenate([pb.hi[i][keep_hi], -pb.lo[i][keep_lo]])
        out[i], res[i] = _ipm_one(cm, h, iters, tol)
    return out, res


def _ipm_one(cm: np.ndarray, h: np.ndarray, iters: int, tol: float) -> tuple[np.ndarray, float]:
    m, n = cm.shape
    x = np.zeros(n)
    s = np.maximum(h - cm @ x, 1.0)
    z = np.ones(m)
    res = np.inf
    for _ in range(iters):
        r_d = x + cm.T @ z
        r_p = cm @ x + s - h
        mu = s @ z / m
        res = max(np.abs(r_d).max(), np.abs(r_p).max(), mu)
        if res < tol:
            break
        w = z / s
        try:
            chol = np.linalg.cholesky(np.eye(n) + (cm.T * w) @ cm)
        except np.linalg.LinAlgError:  # the duals diverge: no feasible point
            return x, np.inf

        def direction(r_c, w=w, r_d=r_d, r_p=r_p, s=s, z=z, chol=chol):
            rhs = -r_d - cm.T @ (w * (r_p - r_c / z))
            dx = np.linalg.solve(chol.T, np.linalg.solve(chol, rhs))
            dz = w * (cm @ dx + r_p - r_c / z)
            return dx, dz, -(r_c + s * dz) / z

        def step(v, dv):
            ratio = np.where(dv < 0, -v / np.where(dv < 0, dv, -1.0), np.inf)
            return min(1.0, ratio.min())

        dx, dz, ds = direction(s * z)
        a = min(step(s, ds), step(z, dz))
        sigma = ((s + a * ds) @ (z + a * dz) / m / mu) ** 3
        dx, dz, ds = direction(s * z + ds * dz - sigma * mu)
        a = 0.99 * min(step(s, ds), step(z, dz))
        x, z, s = x + a * dx, z + a * dz, s + a * ds
    return x, res
