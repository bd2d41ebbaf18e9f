"""Batched solvers for the scaled corridor QP, behind one small interface.

Every problem of a batch has the form (``qp.corridor`` builds it)

    minimize 1/2 |x|^2 + q^T x   subject to   l <= G x <= u,      G^T G = diag(lam),

with ``G`` and ``lam`` shared by the whole batch and ``q, l, u`` per problem. A solver returns a
``QPResult``: the primal ``x``, the slack ``w`` (``G x`` projected onto ``[l, u]``), the dual ``y``
(OSQP's convention: ``y > 0`` on an active upper bound, ``y < 0`` on a lower one), the iteration
count and ``dy``, the change of ``y`` over the last ``check_every`` iterations (the primal
infeasibility certificate of OSQP, Stellato et al. 2020, Sec. 3.4).

* ``admm``: OSQP's iteration (Stellato et al. 2020, Alg. 1) written for the batch. Because the
  objective is ``|x|^2 / 2`` and ``G^T G`` is diagonal, the linear system of every step is diagonal
  for *any* step size, so each problem adapts its own ``rho`` (OSQP's rule) at no factorization
  cost. Runs in chunks of ``check_every`` steps; after each chunk ``polish`` tries to certify the
  exact optimum from the current active-set guess, and the loop stops when every problem is done
  (problems that are done are frozen). Not differentiated (``qp.corridor`` supplies the gradient).
* ``boxosqp``: jaxopt's ``BoxOSQP`` on the same problem, one problem at a time under ``lax.map``
  (or all at once under ``vmap``), then one ``polish``.

Both are called with ``q = 0`` by ``qp.corridor`` (the particular solution is already the
unconstrained optimum); ``q`` is kept so the interface is the general one.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qp.options import SmoothOptions

__all__ = [
    "QPResult",
    "active_set_solve",
    "active_set_vjp",
    "admm",
    "boxosqp",
    "gap",
    "infeasible",
    "polish",
    "residuals",
]

RHO_MIN, RHO_MAX = 1e-3, 1e4
"""Range of the adaptive ADMM step size."""
RHO_ADAPT_RATIO = 5.0
"""OSQP's ``adaptive_rho_tolerance``: rho changes only when the suggested factor is this far
from 1."""


class QPResult(NamedTuple):
    x: jax.Array  # [B, nz] primal
    w: jax.Array  # [B, m] slack, in [l, u]
    y: jax.Array  # [B, m] dual of l <= G x <= u
    iterations: jax.Array  # [B] int32
    dy: jax.Array  # [B, m] change of y over the last chunk (infeasibility certificate)


def residuals(
    g: jax.Array, q: jax.Array, x: jax.Array, w: jax.Array, y: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Primal ``|G x - w|_inf`` (row units) and dual ``|x + q + G^T y|_inf``, each ``[B]``."""
    r_prim = jnp.max(jnp.abs(x @ g.T - w), axis=-1, initial=0.0)
    r_dual = jnp.max(jnp.abs(x + q + y @ g), axis=-1)
    return r_prim, r_dual


def gap(
    g: jax.Array, q: jax.Array, lb: jax.Array, ub: jax.Array, x: jax.Array, y: jax.Array
) -> jax.Array:
    """Duality gap ``p(x) - d(y)`` of each problem, ``[B]`` (objective units, >= 0 at optimum).

    ``p(x) = |x|^2/2 + q^T x``; ``d(y) = -|q + G^T y|^2/2 - u^T max(y, 0) - l^T min(y, 0)``.
    Where ``x`` is feasible, ``p(x) - p* <= gap``.
    """
    p = 0.5 * jnp.sum(x * x, -1) + jnp.sum(q * x, -1)
    r = q + y @ g
    support = jnp.sum(ub * jnp.maximum(y, 0.0) + lb * jnp.minimum(y, 0.0), -1)
    return p + 0.5 * jnp.sum(r * r, -1) + support


def infeasible(
    g: jax.Array, lb: jax.Array, ub: jax.Array, dy: jax.Array, eps: float = 1e-3
) -> jax.Array:
    """OSQP's primal infeasibility certificate on ``dy``: ``[B]`` bool.

    ``|G^T dy|_inf <= eps |dy|_inf`` and ``u^T max(dy, 0) + l^T min(dy, 0) < -eps |dy|_inf``.
    """
    norm = jnp.max(jnp.abs(dy), -1, initial=0.0)
    safe = jnp.maximum(norm, 1e-30)[..., None]
    d = dy / safe
    at = jnp.max(jnp.abs(d @ g), -1)
    lhs = jnp.sum(ub * jnp.maximum(d, 0.0) + lb * jnp.minimum(d, 0.0), -1)
    return (norm > 1e-20) & (at <= eps) & (lhs < -eps)


def _active_qr(
    g: jax.Array, idx: jax.Array, mask: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """QR of ``G_A^T`` for the rows ``idx`` ``[B, k]`` (``mask == 0``: padding), in plain XLA ops.

    Classical Gram-Schmidt with one re-orthogonalization (CGS2), column by column. Returns ``Q``
    ``[B, nz, k]`` (padding and dependent columns zero), ``R`` ``[B, k, k]`` (their rows and columns
    replaced by the identity) and the effective mask (``mask`` without rows that depend on earlier
    ones), so ``Q Q^T`` projects on the row space of ``G_A`` and ``R^T Q^T = G_A`` on the kept rows.
    QR, not the normal equations ``G_A G_A^T``, keeps float32 usable: the Gram matrix of the
    active acceleration rows near a stop reaches a condition number of ~1e9. Not LAPACK: jaxlib's
    batched LAPACK kernels (QR, triangular solve) deadlocked here on a 2-core CPU when two of them
    ran concurrently at batch >= 128 (each blocks a pool thread waiting for its own batch tasks).
    """
    a = jnp.swapaxes(g[idx] * mask[..., None], -1, -2)  # [B, nz, k]
    b, nz, k = a.shape
    eye = jnp.eye(k, dtype=a.dtype)

    def column(j, carry):
        qm, r, keep = carry
        v = jax.lax.dynamic_index_in_dim(a, j, axis=2, keepdims=False)  # [B, nz]
        norm0 = jnp.linalg.norm(v, axis=-1)
        coef = jnp.zeros((b, k), a.dtype)
        for _ in range(2):  # Q's columns >= j are still zero
            c = jnp.einsum("bnk,bn->bk", qm, v)
            v = v - jnp.einsum("bnk,bk->bn", qm, c)
            coef = coef + c
        rjj = jnp.linalg.norm(v, axis=-1)
        dep = rjj <= 1e-5 * norm0  # padding (norm0 = 0) or numerically dependent on earlier rows
        qj = jnp.where(dep[:, None], 0.0, v / jnp.where(dep, 1.0, rjj)[:, None])
        col = jnp.where(dep[:, None], eye[j], coef + rjj[:, None] * eye[j])  # R[:, :, j]
        qm = jax.lax.dynamic_update_index_in_dim(qm, qj, j, axis=2)
        r = jax.lax.dynamic_update_index_in_dim(r, col, j, axis=2)
        keep = jax.lax.dynamic_update_index_in_dim(keep, (~dep).astype(a.dtype), j, axis=1)
        return qm, r, keep

    init = (jnp.zeros_like(a), jnp.zeros((b, k, k), a.dtype), jnp.zeros((b, k), a.dtype))
    qm, r, keep = jax.lax.fori_loop(0, k, column, init)
    return qm, r, keep * mask


def _solve_upper(r: jax.Array, c: jax.Array, transpose: bool) -> jax.Array:
    """``R x = c`` (back substitution) or ``R^T x = c`` (forward), ``R`` ``[B, k, k]`` upper
    triangular, ``c`` ``[B, k]``; plain XLA ops (see ``_active_qr``)."""
    k = r.shape[-1]

    def step(i, x):
        j = i if transpose else k - 1 - i
        row = r[:, :, j] if transpose else r[:, j, :]  # unsolved entries of x are still zero
        xj = (c[:, j] - jnp.sum(row * x, -1)) / r[:, j, j]
        return x.at[:, j].set(xj)

    return jax.lax.fori_loop(0, k, step, jnp.zeros_like(c))


def active_set_solve(
    g: jax.Array, q: jax.Array, bnd: jax.Array, idx: jax.Array, mask: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Solves ``min |x|^2/2 + q^T x  s.t.  G_A x = b_A``: returns ``x`` ``[B, nz]`` and the
    multipliers ``nu`` ``[B, k]`` (``x + q + G_A^T nu = 0``). ``bnd`` ``[B, k]``.

    With ``G_A^T = Q R``: ``x = -(I - Q Q^T) q + Q R^-T b_A`` and ``nu = -R^-1 (Q^T q + R^-T b_A)``.
    Rows that depend on earlier ones get ``nu = 0`` (callers check feasibility)."""
    qm, r, keep = _active_qr(g, idx, mask)
    t = _solve_upper(r, bnd * keep, transpose=True)
    qtq = jnp.einsum("bnk,bn->bk", qm, q)
    x = -q + jnp.einsum("bnk,bk->bn", qm, qtq + t)
    nu = -_solve_upper(r, qtq + t, transpose=False) * keep
    return x, nu


def active_set_vjp(
    g: jax.Array, idx: jax.Array, mask: jax.Array, ct: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Reverse mode of ``active_set_solve`` in ``(q, b_A)`` for the cotangent ``ct`` of ``x``:
    ``q_bar = -(I - Q Q^T) ct``, ``b_bar = R^-1 Q^T ct``."""
    qm, r, keep = _active_qr(g, idx, mask)
    qtc = jnp.einsum("bnk,bn->bk", qm, ct)
    q_bar = -(ct - jnp.einsum("bnk,bk->bn", qm, qtc))
    b_bar = _solve_upper(r, qtc, transpose=False) * keep
    return q_bar, b_bar


def polish_tolerance(opts: SmoothOptions, dtype: jnp.dtype) -> float:
    """Feasibility slack of an accepted polished point (row units): ``min(tol, 1e-4)`` in float32
    (rounding of ``G x`` is ~1e-6 here), ``min(tol, 1e-8)`` in float64."""
    return min(opts.tol, 1e-4 if jnp.dtype(dtype) == jnp.float32 else 1e-8)


def polish(
    g: jax.Array,
    q: jax.Array,
    lb: jax.Array,
    ub: jax.Array,
    w: jax.Array,
    y: jax.Array,
    max_active: int,
    feas_tol: float,
    refine: int = 16,
    skip: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Solution polishing (OSQP's, Stellato et al. 2020 Sec. 4), batched, refined and certified.

    Guesses the active set from ``(w, y)`` (lower if ``w - l < -y``, upper if ``u - w < y``) and
    solves the equality-constrained KKT system on it (``active_set_solve``; at most ``max_active``
    rows, a static size). Then, up to ``refine`` times (an active-set step), drops the row whose
    multiplier is most wrong-signed or, if none, adds the most violated row, and solves again; the
    loop stops once every problem not in ``skip`` is certified. A result is accepted only if it is
    a KKT point: every row within ``feas_tol`` of its bounds and every multiplier of the right
    sign, so an accepted point is the optimum (to rounding). Returns ``x, w, y, ok`` (``ok``
    ``[B]``; where not ok the other values are meaningless).
    """
    b, m = lb.shape
    k = min(max_active, m, g.shape[1])
    rows = jnp.arange(b, dtype=jnp.int32)[:, None]

    def solve(up, lo):
        act = up | lo
        score, idx = jax.lax.top_k(jnp.where(act, 1.0 + jnp.abs(y), 0.0), k)  # [B, k]
        mask = (score > 0).astype(q.dtype)
        bnd = jnp.where(up, ub, lb)[rows, idx]  # [B, k]
        x, nu = active_set_solve(g, q, bnd, idx, mask)
        y_new = jnp.zeros_like(y).at[rows, idx].add(nu)
        gx = x @ g.T
        fits = jnp.sum(act, -1) <= k
        dual_ok = jnp.all(jnp.where(up, y_new >= 0, True) & jnp.where(lo, y_new <= 0, True), -1)
        feas = jnp.all((gx <= ub + feas_tol) & (gx >= lb - feas_tol), -1)
        ok = fits & dual_ok & feas & jnp.all(jnp.isfinite(x), -1)
        w_new = jnp.where(up, ub, jnp.where(lo, lb, jnp.clip(gx, lb, ub)))
        return x, w_new, y_new, ok, gx

    up = (ub - w) < y
    lo = (w - lb) < -y
    x, w_out, y_out, ok, gx = solve(up, lo)

    def step(_, c):
        # One change per step (no cycling): drop the row with the most wrong-signed multiplier,
        # or, if there is none, add the most violated row.
        up, lo, y_cur, gx, x, w_out, y_out, ok = c
        wrong = jnp.where(up, -y_cur, 0.0) + jnp.where(lo, y_cur, 0.0)  # > 0: wrong sign
        viol = jnp.maximum(gx - ub, lb - gx)  # > 0: violated
        has_wrong = jnp.max(wrong, -1) > 0
        drop = jax.nn.one_hot(jnp.argmax(wrong, -1), m, dtype=bool) & has_wrong[:, None]
        add = (
            jax.nn.one_hot(jnp.argmax(viol, -1), m, dtype=bool)
            & (~has_wrong & (jnp.max(viol, -1) > feas_tol))[:, None]
        )
        up = (up & ~drop) | (add & (gx > ub))
        lo = (lo & ~drop) | (add & (gx < lb))
        x2, w2, y2, ok2, gx = solve(up, lo)
        take = (~ok)[:, None]
        x, w_out, y_out = (jnp.where(take, a2, a) for a, a2 in ((x, x2), (w_out, w2), (y_out, y2)))
        return up, lo, y2, gx, x, w_out, y_out, ok | ok2

    skip = jnp.zeros((b,), bool) if skip is None else skip  # e.g. problems already solved

    def cond(c):
        return (c[0] < refine) & ~jnp.all(c[-1] | skip)

    def body(c):
        return (c[0] + 1,) + step(None, c[1:])

    carry = (jnp.int32(0), up, lo, y_out, gx, x, w_out, y_out, ok)
    *_, x, w_out, y_out, ok = jax.lax.while_loop(cond, body, carry)
    return x, w_out, y_out, ok


def _admm_chunk(
    g: jax.Array,
    lam: jax.Array,
    q: jax.Array,
    lb: jax.Array,
    ub: jax.Array,
    carry: tuple[jax.Array, jax.Array, jax.Array],
    rho: jax.Array,
    steps: jax.Array | int,
    opts: SmoothOptions,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """``steps`` OSQP iterations; ``rho`` ``[B, 1]``. The x-update is diagonal (``G^T G``)."""
    sigma, alpha = opts.sigma, opts.alpha
    denom = 1.0 + sigma + rho * lam  # [B, nz]

    def step(_, c):
        x, w, y = c
        xt = (sigma * x - q + (rho * w - y) @ g) / denom
        wt = xt @ g.T
        x = alpha * xt + (1.0 - alpha) * x
        wh = alpha * wt + (1.0 - alpha) * w
        v = wh + y / rho
        w = jnp.clip(v, lb, ub)
        y = rho * (v - w)  # exactly 0 on rows whose projection is inactive
        return x, w, y

    return jax.lax.fori_loop(0, steps, step, carry)


def admm(
    g: np.ndarray,
    lam: np.ndarray,
    q: jax.Array,
    lb: jax.Array,
    ub: jax.Array,
    x0: jax.Array,
    opts: SmoothOptions,
    done_fn: Callable[[jax.Array, jax.Array, jax.Array], jax.Array],
) -> QPResult:
    """OSQP's ADMM for the whole batch with per-problem adaptive ``rho`` (see module doc).

    ``q, x0`` ``[B, nz]``, ``l, u`` ``[B, m]``; ``done_fn(x, w, y) -> [B]`` bool decides
    convergence after each chunk (``qp.corridor`` passes its tolerance test).
    """
    dt = q.dtype
    g = jnp.asarray(g, dt)
    lam = jnp.asarray(lam, dt)
    b = q.shape[0]
    polish_rows = opts.polish_max_active
    feas_tol = polish_tolerance(opts, dt)
    x = x0
    w = jnp.clip(x @ g.T, lb, ub)
    y = jnp.zeros_like(w)
    rho = jnp.full((b, 1), opts.rho, dt)
    done = done_fn(x, w, y)
    iters = jnp.zeros((b,), jnp.int32)
    state = (jnp.int32(0), x, w, y, rho, done, iters, jnp.zeros_like(w))

    def cond(s):
        k, *_, done, _, _ = s
        return (k < opts.max_iter) & ~jnp.all(done)

    def body(s):
        k, x, w, y, rho, done, iters, dy = s
        steps = jnp.minimum(jnp.int32(opts.check_every), jnp.int32(opts.max_iter) - k)
        x1, w1, y1 = _admm_chunk(g, lam, q, lb, ub, (x, w, y), rho, steps, opts)
        k = k + steps
        keep = done[:, None]
        dy = jnp.where(keep, dy, y1 - y)
        x, w, y = (jnp.where(keep, a, a1) for a, a1 in ((x, x1), (w, w1), (y, y1)))
        iters = jnp.where(done, iters, k)
        if polish_rows:
            xp, wp, yp, ok = polish(
                g, q, lb, ub, w, y, polish_rows, feas_tol, opts.polish_refine, skip=done
            )
            ok = ok & ~done & done_fn(xp, wp, yp)
            keep = ok[:, None]
            x, w, y = (jnp.where(keep, a1, a) for a, a1 in ((x, xp), (w, wp), (y, yp)))
            dy = jnp.where(keep, 0.0, dy)
            done = done | ok
        done = done | done_fn(x, w, y)
        # OSQP's step-size rule on relative residuals, per problem.
        gx = x @ g.T
        gty = y @ g
        rp = jnp.max(jnp.abs(gx - w), -1, initial=0.0) / jnp.maximum(
            jnp.maximum(
                jnp.max(jnp.abs(gx), -1, initial=0.0), jnp.max(jnp.abs(w), -1, initial=0.0)
            ),
            1e-30,
        )
        rd = jnp.max(jnp.abs(x + q + gty), -1) / jnp.maximum(
            jnp.maximum(jnp.max(jnp.abs(x), -1), jnp.max(jnp.abs(gty), -1, initial=0.0)),
            jnp.maximum(jnp.max(jnp.abs(q), -1), 1e-30),
        )
        factor = jnp.sqrt(rp / jnp.maximum(rd, 1e-30))
        change = (factor > RHO_ADAPT_RATIO) | (factor < 1.0 / RHO_ADAPT_RATIO)
        change = change & ~done & jnp.isfinite(factor)
        rho = jnp.where(change[:, None], jnp.clip(rho * factor[:, None], RHO_MIN, RHO_MAX), rho)
        return k, x, w, y, rho, done, iters, dy

    _, x, w, y, _, _, iters, dy = jax.lax.while_loop(cond, body, state)
    return QPResult(x=x, w=w, y=y, iterations=iters, dy=dy)


def boxosqp(
    g: np.ndarray,
    lam: np.ndarray,
    q: jax.Array,
    lb: jax.Array,
    ub: jax.Array,
    x0: jax.Array,
    opts: SmoothOptions,
) -> QPResult:
    """jaxopt ``BoxOSQP`` on each problem (``eq_qp_solve`` and ``stepsize_updates_frequency`` from
    the options, tolerance ``tol``, at most ``max_iter`` iterations), warm-started at ``x0``.

    ``dy`` comes from ``check_every`` further iterations of ``admm``'s step from BoxOSQP's
    final point, so that the infeasibility flag means the same for both solvers; the result is then
    polished (``polish``) as ``admm``'s are.
    """
    from jaxopt import BoxOSQP
    from jaxopt.base import KKTSolution

    dt = q.dtype
    gj = jnp.asarray(g, dt)
    eye = jnp.eye(g.shape[1], dtype=dt)
    solver = BoxOSQP(
        eq_qp_solve=opts.boxosqp_eq_qp_solve,
        stepsize_updates_frequency=opts.boxosqp_stepsize_updates_frequency,
        tol=opts.tol,
        maxiter=opts.max_iter,
        rho_start=opts.rho,
        sigma=opts.sigma,
        momentum=opts.alpha,
        implicit_diff=False,
        jit=True,
    )

    def one(args):
        qi, li, ui, xi = args
        wi = jnp.clip(gj @ xi, li, ui)
        init = KKTSolution(primal=(xi, wi), dual_eq=jnp.zeros_like(wi), dual_ineq=None)
        sol, st = solver.run(init, params_obj=(eye, qi), params_eq=gj, params_ineq=(li, ui))
        x, w = sol.primal
        return x, w, sol.dual_eq, jnp.asarray(st.iter_num, jnp.int32)

    args = (q, lb, ub, x0)
    if opts.boxosqp_batch == "vmap":
        x, w, y, iters = jax.vmap(one)(args)
    else:
        x, w, y, iters = jax.lax.map(one, args)
    rho = jnp.full((q.shape[0], 1), opts.rho, dt)
    _, _, y1 = _admm_chunk(
        gj, jnp.asarray(lam, dt), q, lb, ub, (x, w, y), rho, opts.check_every, opts
    )
    dy = y1 - y
    if opts.polish_max_active:
        xp, wp, yp, ok = polish(
            gj,
            q,
            lb,
            ub,
            w,
            y,
            opts.polish_max_active,
            polish_tolerance(opts, dt),
            opts.polish_refine,
        )
        keep = ok[:, None]
        x, w, y = (jnp.where(keep, a1, a) for a, a1 in ((x, xp), (w, wp), (y, yp)))
        dy = jnp.where(keep, 0.0, dy)
    return QPResult(x=x, w=w, y=y, iterations=iters, dy=dy)
