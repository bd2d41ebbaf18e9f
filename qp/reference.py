"""The corridor QP handed to the C OSQP solver (the ``osqp`` package), for tests and benchmarks.

``osqp`` is a test/benchmark dependency (the ``dev`` extra), imported lazily. Everything here is
numpy float64 and runs in a Python loop, one problem (one axis of one trajectory) at a time.
"""

from __future__ import annotations

import contextlib
import dataclasses
import os
import sys
import time

import numpy as np

from qp.corridor import CorridorQP

__all__ = ["OsqpResult", "corridor_data", "osqp_solve", "snap_cost_of"]


@dataclasses.dataclass
class OsqpResult:
    coeffs: np.ndarray  # [B, K, n+1, 2]
    iterations: np.ndarray  # [B] max over the two axes
    solved: np.ndarray  # [B] bool, both axes 'solved'
    seconds: float  # wall time of the solve loop (setup of the shared solver excluded)


def corridor_data(
    qp: CorridorQP, data: np.ndarray, half_rows: np.ndarray | None = None
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """Per-problem bounds and warm starts of ``data`` ``[B, D, 2]`` (problems (trajectory, axis)).

    Returns ``d`` ``[2B, D]`` (relative to the first waypoint, as ``qp.corridor`` solves it),
    ``l, u`` ``[2B, m]``, ``xi0`` ``[2B, nz]``.
    """
    data = np.asarray(data, np.float64)
    b, p_n = data.shape[0], data.shape[1] - 4
    rel = data.copy()
    rel[:, :p_n] -= data[:, :1]
    d = np.swapaxes(rel, -1, -2).reshape(2 * b, -1)
    half = np.tile(qp.half_rows if half_rows is None else half_rows, (b, 1))
    c = d @ qp.bound_map.T
    return d, c - half, c + half, d @ qp.xi0_map.T


def osqp_solve(
    qp: CorridorQP,
    data: np.ndarray,
    eps: float = 1e-3,
    max_iter: int = 4000,
    polish: bool = False,
    warm_start: bool = True,
    **settings: object,
) -> OsqpResult:
    """Solves every problem with C OSQP: one solver set up once (the matrices are shared), then
    ``update(l=, u=)`` and ``warm_start(x=min_snap)`` per problem, as a C user would.

    ``eps`` is both ``eps_abs`` and ``eps_rel``; other OSQP settings pass through.
    """
    import osqp
    import scipy.sparse as sp

    d, lb, ub, xi0 = corridor_data(qp, data)
    nz = qp.num_vars
    solver = osqp.OSQP()
    solver.setup(
        P=sp.identity(nz, format="csc"),
        q=np.zeros(nz),
        A=sp.csc_matrix(qp.g),
        l=lb[0],
        u=ub[0],
        eps_abs=eps,
        eps_rel=eps,
        max_iter=max_iter,
        polishing=polish,
        verbose=False,
        **settings,
    )
    xs = np.zeros((d.shape[0], nz))
    iters = np.zeros(d.shape[0], int)
    ok = np.zeros(d.shape[0], bool)
    with _quiet_stdout() if polish else contextlib.nullcontext():  # polish prints from C
        t0 = time.perf_counter()
        for i in range(d.shape[0]):
            solver.update(l=lb[i], u=ub[i])
            if warm_start:
                solver.warm_start(x=xi0[i], y=np.zeros(qp.num_rows))
            res = solver.solve(raise_error=False)
            xs[i] = res.x
            iters[i] = res.info.iter
            ok[i] = res.info.status == "solved"
        seconds = time.perf_counter() - t0
    x = d @ qp.x_map.T + xs @ qp.x_xi.T  # [2B, C]
    b = data.shape[0]
    coeffs = x.reshape(b, 2, -1, qp.order + 1).transpose(0, 2, 3, 1)
    coeffs[:, :, 0, :] += np.asarray(data, np.float64)[:, :1, :]
    return OsqpResult(
        coeffs=coeffs,
        iterations=iters.reshape(b, 2).max(-1),
        solved=ok.reshape(b, 2).all(-1),
        seconds=seconds,
    )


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


def snap_cost_of(qp: CorridorQP, coeffs: np.ndarray) -> np.ndarray:
    """``J = sum_axes x^T H x`` of coefficients ``[B, K, n+1, 2]``: ``[B]`` (float64)."""
    c = np.asarray(coeffs, np.float64)
    x = c.transpose(0, 3, 1, 2).reshape(c.shape[0], 2, -1)
    return np.einsum("bac,cd,bad->b", x, qp.hessian, x)


def ipm_solve(
    g: np.ndarray, lb: np.ndarray, ub: np.ndarray, iters: int = 80, tol: float = 1e-9
) -> tuple[np.ndarray, np.ndarray]:
    """Mehrotra predictor-corrector interior point for ``min |x|^2/2 s.t. l <= G x <= u``.

    A dense float64 numpy solver, batched over problems (``l, u`` ``[B, m]``): an independent,
    tight reference (about 20-40 Newton steps to 1e-9). Returns ``x`` ``[B, nz]`` and the largest
    final KKT residual per problem ``[B]``.
    """
    b, m = lb.shape
    nz = g.shape[1]
    cm = np.concatenate([g, -g], 0)  # [2m, nz]: C x <= h
    h = np.concatenate([ub, -lb], 1)  # [B, 2m]
    x = np.zeros((b, nz))
    s = np.maximum(h - x @ cm.T, 1.0)
    z = np.ones_like(s)
    eye = np.eye(nz)
    res = np.full(b, np.inf)

    def solve(w, rhs_x):
        wg = w[:, :m] + w[:, m:]  # C^T W C = G^T (W_u + W_l) G
        k = eye + (g.T[None] * wg[:, None, :]) @ g
        return np.linalg.solve(k, rhs_x[..., None])[..., 0]

    def step_len(v, dv):
        ratio = np.where(dv < 0, -v / np.where(dv < 0, dv, -1.0), np.inf)
        return np.minimum(1.0, ratio.min(-1))

    for _ in range(iters):
        r_d = x + z @ cm
        r_p = x @ cm.T + s - h
        mu = np.sum(s * z, -1) / (2 * m)
        res = np.maximum(np.abs(r_d).max(-1), np.maximum(np.abs(r_p).max(-1), mu))
        todo = res > tol
        if not todo.any():
            break
        w = z / s

        def direction(r_c, w=w, r_d=r_d, r_p=r_p, s=s, z=z):
            dx = solve(w, -r_d - (w * (r_p - r_c / z)) @ cm)
            dz = w * (dx @ cm.T + r_p - r_c / z)
            ds = -(r_c + s * dz) / z
            return dx, dz, ds

        dx, dz, ds = direction(s * z)
        a = np.minimum(step_len(s, ds), step_len(z, dz))[:, None]
        mu_aff = np.sum((s + a * ds) * (z + a * dz), -1) / (2 * m)
        sigma = (mu_aff / mu) ** 3
        dx, dz, ds = direction(s * z + ds * dz - (sigma * mu)[:, None])
        a = 0.99 * np.minimum(step_len(s, ds), step_len(z, dz))[:, None]
        a = np.where(todo[:, None], a, 0.0)  # converged problems stay put
        x, z, s = x + a * dx, z + a * dz, s + a * ds
    return x, res
