"""Batched solvers for the scaled corridor QP of a trajectory (both axes), behind one interface.

Every problem of a batch has the form (``qp.corridor`` builds it; ``x = [x_0, x_1]`` the whitened
free coefficients of the two axes, ``[2, nz]``; without separation rows each axis is a problem of
its own, ``A = 1``)

    minimize    1/2 |x|^2
    subject to  lb_a <= G x_a <= ub_a                  axis rows ``[2, m]``,  G^T G = diag(lam)
                n_jl . (G x_0, G x_1)_j >= c_jl        separation rows ``[J, L]`` on row j < J

with ``G`` and ``lam`` shared by the whole batch and the bounds and normals per problem; the first
``J`` rows of ``G`` are the positions at the sample times, so a separation row is a half-plane on
the position at one time. Listing all rows one after the other gives the *virtual rows*
``lo_v <= A x <= hi_v`` (``U = 2m + J L`` rows, ``A`` per problem): the form of BoxOSQP, C OSQP,
polishing and the gradient. Duals follow OSQP (``x + A^T y = 0`` at the optimum; ``y > 0`` on an
active upper bound, ``y < 0`` on a lower one).

* ``admm``: OSQP's iteration (Stellato et al. 2020, Alg. 1) for the batch with the constraint set
  ``C`` of the slack ``w = G x`` written per sample time: an interval for every row, and for the
  two position rows of one time the polygon box ∩ half-planes (``qp.polygon``, exact projection).
  The matrix is ``G`` whatever the separation rows, so ``1 + sigma + rho G^T G`` stays diagonal:
  every problem adapts its own ``rho`` at no factorization cost. Runs in chunks of
  ``check_every`` steps; after each, a polish tries to certify the exact optimum, converged
  problems are frozen, problems with OSQP's primal infeasibility certificate stop, and the best
  feasible point seen so far is kept. Groups of ``chunk`` problems run one after the other
  (``lax.map``), so a slow problem holds back only its group.
* ``boxosqp``: jaxopt's ``BoxOSQP`` on the virtual rows (its infeasibility check on), problem by
  problem under ``lax.map`` (or ``vmap``), then the same polish.

Neither is differentiated: ``qp.corridor.solve_qp`` supplies the gradient from the active set.
"""

from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qp import polygon
from qp.options import SolverOptions

__all__ = [
    "QPResult",
    "Rows",
    "active_set_solve",
    "active_qr",
    "admm",
    "boxosqp",
    "criteria",
    "polish",
    "solve_upper",
    "virtual",
]

RHO_MIN, RHO_MAX = 1e-3, 1e4
"""Range of the adaptive ADMM step size."""
RHO_ADAPT_RATIO = 5.0
"""OSQP's ``adaptive_rho_tolerance``: rho changes only when the suggested factor is this far
from 1."""
FREE = 1e6
"""Upper bound of a separation row (row units): never binding."""
W_MAX = {"float32": 1e7, "float64": 1e14}
"""Cap of the interior-point weights ``z / s`` (row units) per dtype: keeps the Newton matrix
finite near convergence."""


class Rows(NamedTuple):
    """The bounds of a batch of problems (everything that changes per problem)."""

    lb: jax.Array  # [B, A, m] axis rows, row units (A = 2 axes, or 1 without separation)
    ub: jax.Array  # [B, A, m]
    normal: jax.Array  # [B, J, L, A] unit normals of the separation rows (0: unused)
    sep_lb: jax.Array  # [B, J, L] lower bounds of the separation rows (row units)
    valid: jax.Array  # [B, J, L] bool: the separation row is used


class QPResult(NamedTuple):
    x: jax.Array  # [B, A, nz] primal (the solution, or the fallback point where not converged)
    y: jax.Array  # [B, U] duals of the virtual rows
    iterations: jax.Array  # [B] int32
    converged: jax.Array  # [B] bool: certified to tolerance
    infeasible: jax.Array  # [B] bool: OSQP's primal infeasibility certificate held
    fallback: jax.Array  # [B] int8: 0 the solution, 1 best feasible point seen, 2 least violation
    primal: jax.Array  # [B] largest row violation of x (row units)
    dual: jax.Array  # [B] relative dual residual of (x, the solver's duals)
    gap: jax.Array  # [B] relative gap bound of (x, the solver's duals)


class Virtual(NamedTuple):
    """The virtual rows ``lo <= A x <= hi`` of a batch: ``A``'s row ``u`` is ``[coef_u0 G[base_u],
    coef_u1 G[base_u]]``."""

    lo: jax.Array  # [B, U]
    hi: jax.Array  # [B, U]
    coef: jax.Array  # [B, U, 2]
    base: np.ndarray  # [U] row of G


def virtual(rows: Rows) -> Virtual:
    """The virtual rows of ``rows``: axis rows of axis 0, of axis 1, then the separation rows."""
    b, na, m = rows.lb.shape
    j, ll = rows.normal.shape[1:3]
    dt = rows.lb.dtype
    eye = jnp.eye(na, dtype=dt)
    coef = jnp.concatenate(
        [
            jnp.broadcast_to(eye[:, None, :], (b, na, m, na)).reshape(b, na * m, na),
            rows.normal.reshape(b, j * ll, na),
        ],
        1,
    )
    lo = jnp.concatenate([rows.lb.reshape(b, -1), rows.sep_lb.reshape(b, -1)], 1)
    hi = jnp.concatenate([rows.ub.reshape(b, -1), jnp.full((b, j * ll), FREE, dt)], 1)
    base = np.concatenate([np.tile(np.arange(m), na), np.repeat(np.arange(j), ll)])
    return Virtual(lo=lo, hi=hi, coef=coef, base=base)


def _axis_values(g: jax.Array, x: jax.Array) -> jax.Array:
    """``G x_a`` for every axis: ``x [B, A, nz]`` -> ``[B, A, m]``."""
    return jnp.einsum("ban,mn->bam", x, g)


def _sep_values(normal: jax.Array, gx: jax.Array) -> jax.Array:
    """Separation row values ``[B, J, L]`` from the axis values ``[B, A, m]``."""
    j = normal.shape[1]
    return jnp.einsum("bjla,baj->bjl", normal, gx[:, :, :j])


def values(g: jax.Array, rows: Rows, x: jax.Array) -> jax.Array:
    """``A x``: every virtual row at ``x [B, A, nz]``, ``[B, U]``."""
    gx = _axis_values(g, x)
    b = x.shape[0]
    return jnp.concatenate([gx.reshape(b, -1), _sep_values(rows.normal, gx).reshape(b, -1)], 1)


def combine(rows: Rows, y: jax.Array) -> jax.Array:
    """Virtual duals ``[B, U]`` -> the dual of the slack ``G x`` ``[B, A, m]``, so that
    ``A^T y = G^T combine(y)`` per axis."""
    b, na, m = rows.lb.shape
    j, ll = rows.normal.shape[1:3]
    y_ax = y[:, : na * m].reshape(b, na, m)
    y_sep = y[:, na * m :].reshape(b, j, ll)
    return y_ax.at[:, :, :j].add(jnp.einsum("bjl,bjla->baj", y_sep, rows.normal))


def _violation(vals: jax.Array, vr: Virtual) -> jax.Array:
    """Largest violation of the virtual rows (row units), ``[B]``."""
    return jnp.max(jnp.maximum(jnp.maximum(vr.lo - vals, vals - vr.hi), 0.0), -1)


def criteria(
    g: jax.Array, rows: Rows, vr: Virtual, x: jax.Array, y: jax.Array, j_half0: jax.Array, tol
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Primal violation, relative dual residual, relative gap bound and ``done``, each ``[B]``.

    ``x [B, A, nz]``, ``y [B, U]`` virtual duals. With ``e = x + A^T y``, the duality gap
    ``p(x) - d(y)`` equals ``sum_u y_u (bound_u - a_u x) + |e|^2 / 2`` (bound: the one of ``y_u``'s
    sign), so ``comp + |e|^2/2`` with ``comp = sum_u |y_u| |bound_u - a_u x|`` bounds
    ``|p(x) - d(y)|`` from above, row by row, with no cancellation between rows or axes. The dual
    function ``d(y) = -|A^T y|^2/2 - support(y)`` is a lower bound of the optimum for every ``y``,
    so a point with every row within ``tol`` (``rp``) and that bound within ``tol`` of half the
    snap cost ``J/2 = |x|^2/2 + j_half0`` (``rel_gap``) is ``tol``-optimal: ``done``. The relative
    dual residual ``|e|_inf / max(1, |x|, |A^T y|)`` is reported only.
    """
    vals = values(g, rows, x)
    rp = _violation(vals, vr)
    aty = jnp.einsum("bam,mn->ban", combine(rows, y), g)
    e = x + aty
    flat = lambda a: a.reshape(a.shape[0], -1)
    scale = jnp.maximum(
        1.0, jnp.maximum(jnp.max(jnp.abs(flat(x)), -1), jnp.max(jnp.abs(flat(aty)), -1))
    )
    rd = jnp.max(jnp.abs(flat(e)), -1) / scale
    bound = jnp.where(y > 0, vr.hi, vr.lo)
    comp = jnp.sum(jnp.where(y != 0, jnp.abs(y) * jnp.abs(bound - vals), 0.0), -1)
    j_half = 0.5 * jnp.sum(flat(x) ** 2, -1) + j_half0
    rel_gap = (comp + 0.5 * jnp.sum(flat(e) ** 2, -1)) / jnp.maximum(j_half, 1e-9)
    finite = jnp.all(jnp.isfinite(flat(x)), -1) & jnp.all(jnp.isfinite(y), -1)
    done = (rp <= tol) & (rel_gap <= tol) & finite
    big = lambda a: jnp.where(jnp.isnan(a), jnp.inf, a)  # diverged duals: inf, never NaN
    return big(rp), big(rd), big(rel_gap), done


# ----------------------------------------------------------------------------- active set


def active_qr(a: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """QR of ``A^T`` for the rows ``a [B, k, n]`` (``mask == 0``: padding), in plain XLA ops.

    Classical Gram-Schmidt with one re-orthogonalization (CGS2), column by column. Returns ``Q``
    ``[B, n, k]`` (padding and dependent columns zero), ``R`` ``[B, k, k]`` (their rows and columns
    replaced by the identity) and the effective mask (``mask`` without rows that depend on earlier
    ones), so ``Q Q^T`` projects on the row space of ``A`` and ``R^T Q^T = A`` on the kept rows.
    QR, not the normal equations ``A A^T``, keeps float32 usable: the Gram matrix of the active
    acceleration rows near a stop reaches a condition number of ~1e9. Not LAPACK: jaxlib's batched
    LAPACK kernels (QR, triangular solve) deadlocked here on a 2-core CPU when two of them ran
    concurrently at batch >= 128 (each blocks a pool thread waiting for its own batch tasks).
    """
    a = jnp.swapaxes(a * mask[..., None], -1, -2)  # [B, n, k]
    b, n, k = a.shape
    eye = jnp.eye(k, dtype=a.dtype)

    def column(j, carry):
        qm, r, keep = carry
        v = jax.lax.dynamic_index_in_dim(a, j, axis=2, keepdims=False)  # [B, n]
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


def solve_upper(r: jax.Array, c: jax.Array, transpose: bool) -> jax.Array:
    """``R x = c`` (back substitution) or ``R^T x = c`` (forward), ``R`` ``[B, k, k]`` upper
    triangular, ``c`` ``[B, k]``; plain XLA ops (see ``active_qr``)."""
    k = r.shape[-1]

    def step(i, x):
        j = i if transpose else k - 1 - i
        row = r[:, :, j] if transpose else r[:, j, :]  # unsolved entries of x are still zero
        xj = (c[:, j] - jnp.sum(row * x, -1)) / r[:, j, j]
        return x.at[:, j].set(xj)

    return jax.lax.fori_loop(0, k, step, jnp.zeros_like(c))


def active_rows(g: jax.Array, vr: Virtual, idx: jax.Array) -> jax.Array:
    """Rows ``idx [B, k]`` of the virtual matrix: ``[B, k, 2 nz]``."""
    base = jnp.asarray(vr.base)[idx]  # [B, k]
    coef = jnp.take_along_axis(vr.coef, idx[..., None], 1)  # [B, k, 2]
    rows = coef[..., None] * g[base][:, :, None, :]  # [B, k, A, nz]
    return rows.reshape(rows.shape[0], rows.shape[1], -1)


def active_set_solve(a: jax.Array, bnd: jax.Array, mask: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Solves ``min |x|^2/2  s.t.  A x = b``: ``x`` ``[B, n]`` and the multipliers ``nu`` ``[B, k]``
    (``x + A^T nu = 0``); ``a [B, k, n]``, ``bnd [B, k]``. With ``A^T = Q R``: ``x = Q R^-T b``,
    ``nu = -R^-1 R^-T b``. Rows that depend on earlier ones get ``nu = 0`` (callers check
    feasibility)."""
    qm, r, keep = active_qr(a, mask)
    t = solve_upper(r, bnd * keep, transpose=True)
    x = jnp.einsum("bnk,bk->bn", qm, t)
    nu = -solve_upper(r, t, transpose=False) * keep
    return x, nu


def _first_max(a: jax.Array) -> jax.Array:
    """One-hot ``[B, U]`` of the first maximum of each row of ``a [B, U]`` (``argmax`` written
    with elementwise ops and plain reductions, so that the float64 interior point lowers inside a
    float32 program: ``argmax``'s lowering builds its initial value in the program's default
    dtype)."""
    u = a.shape[-1]
    iota = jnp.arange(u, dtype=jnp.int32)
    at_max = a == jnp.max(a, -1, keepdims=True)
    first = jnp.min(jnp.where(at_max, iota, u), -1, keepdims=True)
    return iota == first


def polish_tolerance(tol: float, dtype: jnp.dtype) -> float:
    """Feasibility slack of an accepted polished point (row units): ``min(tol, 1e-4)`` in float32
    (rounding of ``A x`` is ~1e-6 here), ``min(tol, 1e-8)`` in float64."""
    return min(tol, 1e-4 if jnp.dtype(dtype) == jnp.float32 else 1e-8)


def polish(
    g: jax.Array,
    rows: Rows,
    vr: Virtual,
    y: jax.Array,
    max_active: int,
    feas_tol: float,
    refine: int,
    skip: jax.Array,
    slack: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Solution polishing (OSQP's, Stellato et al. 2020 Sec. 4), batched, refined and certified.

    The active set is guessed from the virtual duals ``y [B, U]``: with the solver's ``slack``
    (its projection of ``A x`` onto the bounds) by OSQP's rule (lower if ``slack - lo < -y``,
    upper if ``hi - slack < y``), else from their signs (the ADMM slack sits on a bound exactly
    where its dual is non-zero). The equality-constrained KKT system on it is solved
    (``active_set_solve``; at most ``max_active`` rows, a static size). Then, up to ``refine``
    times, the row whose multiplier is most wrong-signed is dropped or, if none, the most violated
    row added, and the system solved again; the loop stops once every problem not in ``skip`` is
    certified. A result is accepted only if it is a KKT point (every row within ``feas_tol``, every
    multiplier of the right sign), so an accepted point is the optimum.
    Returns ``x [B, A, nz]``, ``y [B, U]``, ``ok [B]`` and ``feasible [B]`` (rows within
    ``feas_tol``, whether or not certified optimal).
    """
    b, u_n = vr.lo.shape
    nz = g.shape[1]
    na = rows.lb.shape[1]
    k = min(max_active, u_n, na * nz)
    brow = jnp.arange(b, dtype=jnp.int32)[:, None]
    dt = vr.lo.dtype

    def solve(up, lo):
        act = up | lo
        score, idx = jax.lax.top_k(jnp.where(act, 1.0 + jnp.abs(y), 0.0), k)  # [B, k]
        mask = (score > 0).astype(dt)
        bnd = jnp.where(up, vr.hi, vr.lo)[brow, idx]
        xf, nu = active_set_solve(active_rows(g, vr, idx), bnd, mask)
        x = xf.reshape(b, na, nz)
        y_new = jnp.zeros_like(y).at[brow, idx].add(nu)
        vals = values(g, rows, x)
        fits = jnp.sum(act, -1) <= k
        dual_ok = jnp.all(jnp.where(up, y_new >= 0, True) & jnp.where(lo, y_new <= 0, True), -1)
        feas = jnp.all((vals <= vr.hi + feas_tol) & (vals >= vr.lo - feas_tol), -1)
        feas = feas & jnp.all(jnp.isfinite(xf), -1)
        return x, y_new, fits & dual_ok & feas, feas, vals

    if slack is None:
        up, lo = y > 0, y < 0
    else:
        up, lo = (vr.hi - slack) < y, (slack - vr.lo) < -y
    x, y_out, ok, feas, vals = solve(up, lo)

    def body(c):
        i, up, lo, y_cur, vals, x, y_out, ok, feas = c
        # One change per step (no cycling): drop the row with the most wrong-signed multiplier,
        # or, if there is none, add the most violated row.
        wrong = jnp.where(up, -y_cur, 0.0) + jnp.where(lo, y_cur, 0.0)  # > 0: wrong sign
        viol = jnp.maximum(vals - vr.hi, vr.lo - vals)  # > 0: violated
        has_wrong = jnp.max(wrong, -1) > 0
        drop = _first_max(wrong) & has_wrong[:, None]
        add = _first_max(viol) & (~has_wrong & (jnp.max(viol, -1) > feas_tol))[:, None]
        up = (up & ~drop) | (add & (vals > vr.hi))
        lo = (lo & ~drop) | (add & (vals < vr.lo))
        x2, y2, ok2, feas2, vals = solve(up, lo)
        take = ~ok
        x = jnp.where(take[:, None, None], x2, x)
        y_out = jnp.where(take[:, None], y2, y_out)
        feas = jnp.where(take, feas2, feas)
        return i + 1, up, lo, y2, vals, x, y_out, ok | ok2, feas

    def cond(c):
        return (c[0] < refine) & ~jnp.all(c[7] | skip)

    carry = (jnp.int32(0), up, lo, y_out, vals, x, y_out, ok, feas)
    *_, x, y_out, ok, feas = jax.lax.while_loop(cond, body, carry)
    return x, y_out, ok, feas


# ----------------------------------------------------------------------------- ADMM


class _Sets(NamedTuple):
    """The constraint set of the slack, per problem: intervals, and polygons on the position rows
    of every sample time (``Lt = 4 + L`` lines each)."""

    lb: jax.Array  # [B, 2, m]
    ub: jax.Array  # [B, 2, m]
    a: jax.Array  # [B, J, Lt, 2]
    c: jax.Array  # [B, J, Lt]
    valid: jax.Array  # [B, J, Lt]


def _sets(rows: Rows) -> _Sets:
    if rows.normal.shape[2] == 0:  # intervals only
        b, dt = rows.lb.shape[0], rows.lb.dtype
        return _Sets(rows.lb, rows.ub, jnp.zeros((b, 0, 4, 2), dt), jnp.zeros((b, 0, 4), dt),
                     jnp.zeros((b, 0, 4), bool))  # fmt: skip
    j = rows.normal.shape[1]
    lo = jnp.swapaxes(rows.lb[:, :, :j], 1, 2)  # [B, J, 2]
    hi = jnp.swapaxes(rows.ub[:, :, :j], 1, 2)
    a, c, valid = polygon.lines(lo, hi, rows.normal, rows.sep_lb, rows.valid)
    return _Sets(rows.lb, rows.ub, a, c, valid)


def _project(sets: _Sets, v: jax.Array, polygons: bool) -> tuple[jax.Array, jax.Array]:
    """Projection of ``v [B, 2, m]`` onto the set; also the line multipliers ``[B, J, Lt]``."""
    w = jnp.clip(v, sets.lb, sets.ub)
    if not polygons:
        return w, jnp.zeros(sets.c.shape, v.dtype)
    j = sets.a.shape[1]
    wp, lam = polygon.project(jnp.swapaxes(v[:, :, :j], 1, 2), sets.a, sets.c, sets.valid)
    return w.at[:, :, :j].set(jnp.swapaxes(wp, 1, 2)), lam


def _dual(rows: Rows, sets: _Sets, w: jax.Array, y: jax.Array, rho: jax.Array, polygons: bool):
    """Virtual duals ``[B, U]`` of the ADMM state (slack ``w``, slack dual ``y``, ``[B, 2, m]``):
    the multipliers of the projection ``w = P(w + y / rho)``."""
    b = w.shape[0]
    if not polygons:
        return y.reshape(b, -1)
    j = rows.normal.shape[1]
    _, lam = _project(sets, w + y / rho, polygons)  # w - v = sum lam_c A_c
    r = rho[:, :, 0]  # [B, 1]
    y_box = jnp.stack([lam[..., 1] - lam[..., 0], lam[..., 3] - lam[..., 2]], 1) * r[..., None]
    y_ax = y.at[:, :, :j].set(y_box)
    y_sep = -lam[..., 4:] * r[..., None]  # [B, J, L]
    return jnp.concatenate([y_ax.reshape(b, -1), y_sep.reshape(b, -1)], 1)


def _infeasible(
    g: jax.Array, sets: _Sets, dy: jax.Array, polygons: bool, eps: float = 1e-3
) -> jax.Array:
    """OSQP's primal infeasibility certificate on the change ``dy [B, 2, m]`` of the slack dual
    over a chunk: ``|G^T dy| <= eps |dy|`` and ``support_C(dy) < -eps |dy|``, ``[B]`` bool."""
    b = dy.shape[0]
    norm = jnp.max(jnp.abs(dy.reshape(b, -1)), -1)
    d = dy / jnp.maximum(norm, 1e-30)[:, None, None]
    at = jnp.max(jnp.abs(jnp.einsum("bam,mn->ban", d, g).reshape(b, -1)), -1)
    supp = sets.ub * jnp.maximum(d, 0.0) + sets.lb * jnp.minimum(d, 0.0)  # [B, 2, m]
    if polygons:
        j = sets.a.shape[1]
        poly = polygon.support(jnp.swapaxes(d[:, :, :j], 1, 2), sets.a, sets.c, sets.valid)
        total = jnp.sum(supp[:, :, j:], (1, 2)) + jnp.sum(poly, -1)
    else:
        total = jnp.sum(supp, (1, 2))
    return (norm > 1e-20) & (at <= eps) & (total < -eps)


def _admm_steps(g, lam, sets, carry, rho, steps, opts: SolverOptions, polygons: bool):
    """``steps`` OSQP iterations; ``rho`` ``[B, 1, 1]``. The x-update is diagonal (``G^T G``)."""
    sigma, alpha = opts.sigma, opts.alpha
    denom = 1.0 + sigma + rho * lam  # [B, 1, nz]

    def step(_, c):
        x, w, y = c
        xt = (sigma * x + jnp.einsum("bam,mn->ban", rho * w - y, g)) / denom
        wt = _axis_values(g, xt)
        x = alpha * xt + (1.0 - alpha) * x
        wh = alpha * wt + (1.0 - alpha) * w
        v = wh + y / rho
        w, _ = _project(sets, v, polygons)
        y = rho * (v - w)  # exactly 0 on rows whose projection is inactive
        return x, w, y

    return jax.lax.fori_loop(0, steps, step, carry)


def _rho_update(g, x, w, y, rho, frozen):
    """OSQP's step-size rule on relative residuals, per problem."""
    b = x.shape[0]
    flat = lambda a: a.reshape(b, -1)
    gx = flat(_axis_values(g, x))
    gty = flat(jnp.einsum("bam,mn->ban", y, g))
    wf, xf = flat(w), flat(x)
    rp = jnp.max(jnp.abs(gx - wf), -1) / jnp.maximum(
        jnp.maximum(jnp.max(jnp.abs(gx), -1), jnp.max(jnp.abs(wf), -1)), 1e-30
    )
    rd = jnp.max(jnp.abs(xf + gty), -1) / jnp.maximum(
        jnp.maximum(jnp.max(jnp.abs(xf), -1), jnp.max(jnp.abs(gty), -1)), 1e-30
    )
    factor = jnp.sqrt(rp / jnp.maximum(rd, 1e-30))
    change = (factor > RHO_ADAPT_RATIO) | (factor < 1.0 / RHO_ADAPT_RATIO)
    change = change & ~frozen & jnp.isfinite(factor)
    new = jnp.clip(rho * factor[:, None, None], RHO_MIN, RHO_MAX)
    return jnp.where(change[:, None, None], new, rho)


class _Best(NamedTuple):
    """The best point seen per problem: lowest objective among the feasible ones, and the one
    of least violation."""

    x: jax.Array  # [B, A, nz] best feasible
    p: jax.Array  # [B] its objective (inf: none seen)
    lv_x: jax.Array  # [B, A, nz] least violation
    lv: jax.Array  # [B] its violation


def _track(best: _Best, x: jax.Array, viol: jax.Array, tol: float) -> _Best:
    p = 0.5 * jnp.sum(x.reshape(x.shape[0], -1) ** 2, -1)
    p = jnp.where(jnp.isfinite(p), p, jnp.inf)
    better = (viol <= tol) & (p < best.p)
    less = viol < best.lv
    return _Best(
        x=jnp.where(better[:, None, None], x, best.x),
        p=jnp.where(better, p, best.p),
        lv_x=jnp.where(less[:, None, None], x, best.lv_x),
        lv=jnp.where(less, viol, best.lv),
    )


def _finish(g, rows, x, y, y_out, done, infeasible, best: _Best, iters, j_half0, tol) -> QPResult:
    """The returned point (the solution, else the best feasible, else the least violating one),
    ``y_out`` (duals for the gradient) and the residuals of the returned point with ``y``."""
    has = jnp.isfinite(best.p)
    pick = jnp.where(done, 0, jnp.where(has, 1, 2)).astype(jnp.int8)
    out = jnp.where((pick == 0)[:, None, None], x, jnp.where(has[:, None, None], best.x, best.lv_x))
    rp, rd, gap, _ = criteria(g, rows, virtual(rows), out, y, j_half0, tol)
    return QPResult(out, y_out, iters, done, infeasible & ~done, pick, rp, rd, gap)


def _admm_group(g, lam, rows: Rows, x0, j_half0, opts: SolverOptions) -> QPResult:
    """ADMM on one group of problems (see the module doc)."""
    dt = x0.dtype
    b = x0.shape[0]
    polygons = rows.normal.shape[2] > 0
    vr = virtual(rows)
    sets = _sets(rows)
    feas_tol = polish_tolerance(opts.tol, dt)
    x = x0
    w, _ = _project(sets, _axis_values(g, x), polygons)
    y = jnp.zeros_like(w)
    rho = jnp.full((b, 1, 1), opts.rho, dt)
    yv = _dual(rows, sets, w, y, rho, polygons)
    viol0 = _violation(values(g, rows, x), vr)
    inf = jnp.full((b,), jnp.inf, dt)
    best = _track(_Best(x, inf, x, inf), x, viol0, opts.tol)
    done = criteria(g, rows, vr, x, yv, j_half0, opts.tol)[3]
    infeas = jnp.zeros((b,), bool)
    iters = jnp.zeros((b,), jnp.int32)
    state = (jnp.int32(0), x, w, y, yv, rho, done, infeas, iters, best)

    def cond(s):
        return (s[0] < opts.max_iter) & ~jnp.all(s[6] | s[7])

    def body(s):
        k, x, w, y, yv, rho, done, infeas, iters, best = s
        stopped = done | infeas
        steps = jnp.minimum(jnp.int32(opts.check_every), jnp.int32(opts.max_iter) - k)
        x1, w1, y1 = _admm_steps(g, lam, sets, (x, w, y), rho, steps, opts, polygons)
        k = k + steps
        new_infeas = _infeasible(g, sets, y1 - y, polygons) & ~stopped
        keep = stopped[:, None, None]
        x, w, y = (jnp.where(keep, a, a1) for a, a1 in ((x, x1), (w, w1), (y, y1)))
        yv = jnp.where(stopped[:, None], yv, _dual(rows, sets, w, y, rho, polygons))
        iters = jnp.where(stopped, iters, k)
        ok = criteria(g, rows, vr, x, yv, j_half0, opts.tol)[3] & ~stopped
        best = _track(best, x, _violation(values(g, rows, x), vr), opts.tol)
        if opts.polish_max_active:
            xp, yp, okp, feas = polish(
                g, rows, vr, yv, opts.polish_max_active, feas_tol, opts.polish_refine,
                skip=stopped | ok,
            )  # fmt: skip
            okp = okp & ~stopped & ~ok & criteria(g, rows, vr, xp, yp, j_half0, opts.tol)[3]
            viol_p = jnp.where(feas, 0.0, jnp.inf)
            best = _track(best, xp, viol_p, opts.tol)
            take = okp[:, None, None]
            x = jnp.where(take, xp, x)
            yv = jnp.where(okp[:, None], yp, yv)
            w = jnp.where(take, _project(sets, _axis_values(g, xp), polygons)[0], w)
            y = jnp.where(take, combine(rows, yp), y)
            ok = ok | okp
        done = done | ok
        infeas = infeas | (new_infeas & ~done)
        rho = _rho_update(g, x, w, y, rho, done | infeas)
        return k, x, w, y, yv, rho, done, infeas, iters, best

    _, x, _, _, yv, _, done, infeas, iters, best = jax.lax.while_loop(cond, body, state)
    return _finish(g, rows, x, yv, yv, done, infeas, best, iters, j_half0, opts.tol)


def _grouped(fn, size: int, *args):
    """Runs ``fn`` on groups of ``size`` problems (``lax.map``; the last group padded by repeating
    its last problem) and stitches the results; ``size = 0`` or ``>= B``: one call."""
    b = jax.tree.leaves(args)[0].shape[0]
    if size == 0 or size >= b:
        return fn(*args)
    n_groups = -(-b // size)
    pad = n_groups * size - b

    def split(a):
        a = jnp.concatenate([a, jnp.repeat(a[-1:], pad, 0)], 0) if pad else a
        return a.reshape((n_groups, size) + a.shape[1:])

    out = jax.lax.map(lambda a: fn(*a), jax.tree.map(split, args))
    return jax.tree.map(lambda a: a.reshape((n_groups * size,) + a.shape[2:])[:b], out)


def admm(
    g: np.ndarray, lam: np.ndarray, rows: Rows, x0: jax.Array, j_half0: jax.Array,
    opts: SolverOptions,
) -> QPResult:  # fmt: skip
    """The batched ADMM (module doc): ``x0 [B, A, nz]`` warm start, ``j_half0 [B]`` half the snap
    cost at ``x = 0`` (for the relative gap)."""
    dt = x0.dtype
    gj, lj = jnp.asarray(g, dt), jnp.asarray(lam, dt)
    return _grouped(
        lambda r, x, j: _admm_group(gj, lj, r, x, j, opts), opts.chunk, rows, x0, j_half0
    )


# ----------------------------------------------------------------------------- BoxOSQP


def explicit_matrix(g: jax.Array, normal: jax.Array) -> jax.Array:
    """The virtual matrix of one problem, ``[U, A nz]``: ``blockdiag(G, .., G)`` (``A`` axes) then
    the separation rows (``normal [J, L, A]``)."""
    m, nz = g.shape
    j, ll, na = normal.shape
    top = jnp.kron(jnp.eye(na, dtype=g.dtype), g)  # [A m, A nz]
    sep = normal[..., None] * g[:j][:, None, None, :]  # [J, L, A, nz]
    return jnp.concatenate([top, sep.reshape(j * ll, na * nz)], 0)


def boxosqp(
    g: np.ndarray, rows: Rows, x0: jax.Array, j_half0: jax.Array, opts: SolverOptions
) -> QPResult:
    """jaxopt ``BoxOSQP`` on each problem's virtual rows (``eq_qp_solve`` and
    ``stepsize_updates_frequency`` from the options, tolerance ``tol``, at most ``max_iter``
    iterations, its primal infeasibility check on), warm-started at ``x0``, then polished as
    ``admm``'s results are. The best feasible of the warm start, BoxOSQP's point and the polished
    point is kept where the problem is not certified."""
    from jaxopt import BoxOSQP
    from jaxopt.base import KKTSolution

    dt = x0.dtype
    gj = jnp.asarray(g, dt)
    b, na, nz = x0.shape
    vr = virtual(rows)
    solver = BoxOSQP(
        eq_qp_solve=opts.boxosqp_eq_qp_solve,
        stepsize_updates_frequency=opts.boxosqp_stepsize_updates_frequency,
        tol=opts.tol,
        maxiter=opts.max_iter,
        rho_start=opts.rho,
        sigma=opts.sigma,
        momentum=opts.alpha,
        check_primal_dual_infeasability=True,
        implicit_diff=False,
        jit=True,
    )
    eye = jnp.eye(na * nz, dtype=dt)

    def one(args):
        normal, lo, hi, xi = args
        a = explicit_matrix(gj, normal)
        xf = xi.reshape(-1)
        zi = jnp.clip(a @ xf, lo, hi)
        init = KKTSolution(primal=(xf, zi), dual_eq=jnp.zeros_like(zi), dual_ineq=None)
        sol, st = solver.run(
            init, params_obj=(eye, jnp.zeros_like(xf)), params_eq=a, params_ineq=(lo, hi)
        )
        infeas = st.status == BoxOSQP.PRIMAL_INFEASIBLE
        x, z = sol.primal
        return x.reshape(na, nz), z, sol.dual_eq, jnp.asarray(st.iter_num, jnp.int32), infeas

    args = (rows.normal, vr.lo, vr.hi, x0)
    run = jax.vmap(one) if opts.boxosqp_batch == "vmap" else lambda a: jax.lax.map(one, a)
    x, z, y, iters, infeas = run(args)
    inf = jnp.full((b,), jnp.inf, dt)
    best = _track(_Best(x0, inf, x0, inf), x0, _violation(values(gj, rows, x0), vr), opts.tol)
    best = _track(best, x, _violation(values(gj, rows, x), vr), opts.tol)
    done = criteria(gj, rows, vr, x, y, j_half0, opts.tol)[3]
    if opts.polish_max_active:
        feas_tol = polish_tolerance(opts.tol, dt)
        xp, yp, okp, feas = polish(
            gj, rows, vr, y, opts.polish_max_active, feas_tol, opts.polish_refine, skip=done,
            slack=z,
        )  # fmt: skip
        okp = okp & ~done & criteria(gj, rows, vr, xp, yp, j_half0, opts.tol)[3]
        best = _track(best, xp, jnp.where(feas, 0.0, jnp.inf), opts.tol)
        x = jnp.where(okp[:, None, None], xp, x)
        y = jnp.where(okp[:, None], yp, y)
        done = done | okp
    return _finish(gj, rows, x, y, y, done, infeas, best, iters, j_half0, opts.tol)


# ----------------------------------------------------------------------------- interior point


def _fold_weights(rows: Rows, omega: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Row weights ``omega [B, U]`` -> per-axis weights of the rows of ``G`` ``[B, A, m]`` and the
    cross weights ``[B, J]`` of the position rows: a separation row on the position row j adds
    ``omega n n^T`` to the 2x2 axis block of that row (``A = 2``; the cross weights are zero
    otherwise)."""
    b, na, m = rows.lb.shape
    j, ll = rows.normal.shape[1:3]
    w_ax = omega[:, : na * m].reshape(b, na, m)
    if na == 1 or ll == 0:
        return w_ax, jnp.zeros((b, j), omega.dtype)
    w_sep = omega[:, na * m :].reshape(b, j, ll)
    nn = jnp.einsum("bjl,bjla,bjlc->bjac", w_sep, rows.normal, rows.normal)  # [B, J, 2, 2]
    w_ax = w_ax.at[:, 0, :j].add(nn[..., 0, 0]).at[:, 1, :j].add(nn[..., 1, 1])
    return w_ax, nn[..., 0, 1]


def _newton_matrix(g: jax.Array, rows: Rows, omega: jax.Array, joint: bool) -> jax.Array:
    """``I + A^T diag(omega) A``: ``[B, 2 nz, 2 nz]`` (``joint``) or per axis ``[B, A, nz, nz]``:
    three weighted Gram matrices of ``G`` (xx, yy, xy; ``_fold_weights``)."""
    nz = g.shape[1]
    eye = jnp.eye(nz, dtype=g.dtype)
    w_ax, w_xy = _fold_weights(rows, omega)
    kaa = eye + jnp.einsum("bam,mn,mk->bank", w_ax, g, g)  # [B, A, nz, nz]
    if not joint:
        return kaa
    gp = g[: w_xy.shape[1]]
    k01 = jnp.einsum("bj,jn,jk->bnk", w_xy, gp, gp)
    top = jnp.concatenate([kaa[:, 0], k01], -1)
    bottom = jnp.concatenate([jnp.swapaxes(k01, -1, -2), kaa[:, 1]], -1)
    return jnp.concatenate([top, bottom], -2)


class _Newton(NamedTuple):
    """The Newton system of one step: ``factor(rows, omega)`` and ``solve(factor, rhs [B, A,
    nz])``."""

    factor: object
    solve: object


def _dense_newton(g: jax.Array, joint: bool) -> _Newton:
    from qp import dense

    def fac(rows, omega):
        k_mat = _newton_matrix(g, rows, omega, joint)
        b, na, nz = rows.lb.shape[0], rows.lb.shape[1], g.shape[1]
        return dense.cholesky(k_mat if joint else k_mat.reshape(b * na, nz, nz))

    def sol(f, rhs):
        b, na, nz = rhs.shape
        if joint:
            return dense.solve(f, rhs.reshape(b, -1)).reshape(b, na, nz)
        return dense.solve(f, rhs.reshape(b * na, nz)).reshape(b, na, nz)

    return _Newton(fac, sol)


def _banded_newton(band, joint: bool) -> _Newton:
    from qp import banded

    def fac(rows, omega):
        w_ax, w_xy = _fold_weights(rows, omega)
        m = rows.lb.shape[2]
        cross = jnp.pad(w_xy, ((0, 0), (0, m - w_xy.shape[1]))) if joint else None
        return banded.factor(*banded.newton_blocks(band, w_ax, cross))

    return _Newton(fac, lambda f, rhs: banded.solve(band, f, rhs))


def _adjoint(g: jax.Array, rows: Rows, v: jax.Array) -> jax.Array:
    """``A^T v`` for virtual-row vectors ``v [B, U]``: ``[B, A, nz]``."""
    return jnp.einsum("bam,mn->ban", combine(rows, v), g)


def _max_step(v: jax.Array, dv: jax.Array, mask: jax.Array) -> jax.Array:
    """Largest ``t <= 1`` with ``v + t dv >= 0`` on ``mask``, ``[B]``."""
    ratio = jnp.where(mask & (dv < 0), -v / jnp.where(dv < 0, dv, -1.0), jnp.inf)
    return jnp.minimum(1.0, jnp.min(ratio, -1))


class _IPMState(NamedTuple):
    """Interior-point iterate of a batch: primal, slacks and duals of both sides of every virtual
    row (unused sides: slack 1, dual 0), and the per-problem flags."""

    x: jax.Array  # [B, A, nz]
    s_l: jax.Array  # [B, U]
    s_u: jax.Array  # [B, U]
    z_l: jax.Array  # [B, U]
    z_u: jax.Array  # [B, U]
    done: jax.Array  # [B] certified
    infeas: jax.Array  # [B] infeasibility certificate
    stalled: jax.Array  # [B] a step left float32's range
    iters: jax.Array  # [B] Newton steps taken
    best: _Best


def _sides(rows: Rows) -> tuple[Virtual, jax.Array, jax.Array]:
    vr = virtual(rows)
    return vr, vr.lo > -0.5 * FREE, vr.hi < 0.5 * FREE


def _ipm_init(g, rows: Rows, x0, tol: float) -> _IPMState:
    """Mehrotra's start: ``x = 0`` (the unconstrained optimum), slacks at least 1, duals 1."""
    vr, has_lo, has_hi = _sides(rows)
    dt, b = x0.dtype, x0.shape[0]
    v = values(g, rows, jnp.zeros_like(x0))
    inf = jnp.full((b,), jnp.inf, dt)
    best = _track(_Best(x0, inf, x0, inf), x0, _violation(values(g, rows, x0), vr), tol)
    flag = jnp.zeros((b,), bool)
    return _IPMState(
        x=jnp.zeros_like(x0),
        s_l=jnp.where(has_lo, jnp.maximum(v - vr.lo, 1.0), 1.0),
        s_u=jnp.where(has_hi, jnp.maximum(vr.hi - v, 1.0), 1.0),
        z_l=has_lo.astype(dt),
        z_u=has_hi.astype(dt),
        done=flag,
        infeas=flag,
        stalled=flag,
        iters=jnp.zeros((b,), jnp.int32),
        best=best,
    )


def _ipm_run(
    g, rows: Rows, j_half0, state: _IPMState, steps: int, tol: float, band=None
) -> _IPMState:
    """Up to ``steps`` Mehrotra predictor-corrector steps; stops once every problem stopped.
    ``band``: a ``qp.banded.BandedNewton`` for the Newton system (``None``: dense)."""
    b, na, nz = state.x.shape
    joint = rows.normal.shape[2] > 0
    newton = _dense_newton(g, joint) if band is None else _banded_newton(band, joint)
    vr, has_lo, has_hi = _sides(rows)
    n_sides = jnp.maximum(jnp.sum(has_lo, -1) + jnp.sum(has_hi, -1), 1).astype(state.x.dtype)
    w_max = W_MAX[jnp.dtype(state.x.dtype).name]

    def direction(factor, w_l, w_u, r_d, r_l, r_u, rc_l, rc_u, s_l, s_u):
        c = -rc_u / s_u - w_u * r_u + rc_l / s_l + w_l * r_l  # [B, U]
        dx = newton.solve(factor, -r_d - _adjoint(g, rows, c))
        adx = values(g, rows, dx)
        ds_l = jnp.where(has_lo, adx + r_l, 0.0)
        ds_u = jnp.where(has_hi, -adx + r_u, 0.0)
        dz_l = jnp.where(has_lo, -rc_l / s_l - w_l * ds_l, 0.0)
        dz_u = jnp.where(has_hi, -rc_u / s_u - w_u * ds_u, 0.0)
        return dx, ds_l, ds_u, dz_l, dz_u

    def step_length(s_l, s_u, z_l, z_u, ds_l, ds_u, dz_l, dz_u):
        return jnp.minimum(
            jnp.minimum(_max_step(s_l, ds_l, has_lo), _max_step(s_u, ds_u, has_hi)),
            jnp.minimum(_max_step(z_l, dz_l, has_lo), _max_step(z_u, dz_u, has_hi)),
        )

    def body(carry):
        k, st = carry
        x, s_l, s_u, z_l, z_u = st.x, st.s_l, st.s_u, st.z_l, st.z_u
        stopped = st.done | st.infeas | st.stalled
        v = values(g, rows, x)
        r_d = x + _adjoint(g, rows, z_u - z_l)
        r_l = jnp.where(has_lo, v - vr.lo - s_l, 0.0)
        r_u = jnp.where(has_hi, vr.hi - v - s_u, 0.0)
        mu = (jnp.sum(s_l * z_l, -1) + jnp.sum(s_u * z_u, -1)) / n_sides  # [B]
        w_l = jnp.where(has_lo, jnp.minimum(z_l / s_l, w_max), 0.0)
        w_u = jnp.where(has_hi, jnp.minimum(z_u / s_u, w_max), 0.0)
        factor = newton.factor(rows, w_l + w_u)
        aff = direction(factor, w_l, w_u, r_d, r_l, r_u, s_l * z_l, s_u * z_u, s_l, s_u)
        _, ds_l, ds_u, dz_l, dz_u = aff
        alpha = step_length(s_l, s_u, z_l, z_u, ds_l, ds_u, dz_l, dz_u)[:, None]
        mu_aff = (
            jnp.sum((s_l + alpha * ds_l) * (z_l + alpha * dz_l), -1)
            + jnp.sum((s_u + alpha * ds_u) * (z_u + alpha * dz_u), -1)
        ) / n_sides
        sigma = jnp.clip(mu_aff / jnp.maximum(mu, 1e-30), 0.0, 1.0) ** 3
        smu = (sigma * mu)[:, None]
        rc_l = jnp.where(has_lo, s_l * z_l + ds_l * dz_l - smu, 0.0)
        rc_u = jnp.where(has_hi, s_u * z_u + ds_u * dz_u - smu, 0.0)
        dx, ds_l, ds_u, dz_l, dz_u = direction(
            factor, w_l, w_u, r_d, r_l, r_u, rc_l, rc_u, s_l, s_u
        )
        alpha = 0.99 * step_length(s_l, s_u, z_l, z_u, ds_l, ds_u, dz_l, dz_u)
        a2, a3 = alpha[:, None], alpha[:, None, None]
        new = (x + a3 * dx, s_l + a2 * ds_l, s_u + a2 * ds_u, z_l + a2 * dz_l, z_u + a2 * dz_u)
        finite = jnp.all(jnp.isfinite(new[0].reshape(b, -1)), -1)
        for part in new[1:]:
            finite = finite & jnp.all(jnp.isfinite(part), -1)
        # A step that left float32's range (Newton matrix too ill conditioned) stops the problem
        # at its last point; stopped problems keep theirs.
        stall = ~finite & ~stopped
        go = ~stopped & finite
        go2, go3 = go[:, None], go[:, None, None]
        x = jnp.where(go3, new[0], x)
        s_l = jnp.where(go2 & has_lo, new[1], s_l)
        s_u = jnp.where(go2 & has_hi, new[2], s_u)
        z_l = jnp.where(go2 & has_lo, new[3], z_l)
        z_u = jnp.where(go2 & has_hi, new[4], z_u)
        y = z_u - z_l
        ok = criteria(g, rows, vr, x, y, j_half0, tol)[3] & ~stopped
        best = _track(st.best, x, _violation(values(g, rows, x), vr), tol)
        # Primal infeasibility: the duals diverge along a Farkas ray (A^T y = 0, support < 0).
        norm = jnp.max(jnp.abs(y), -1)
        yn = y / jnp.maximum(norm, 1e-30)[:, None]
        at = jnp.max(jnp.abs(_adjoint(g, rows, yn).reshape(b, -1)), -1)
        supp = jnp.sum(jnp.where(yn > 0, vr.hi, vr.lo) * yn, -1)
        cert = (norm > 1e3) & (at <= 1e-3) & (supp < -1e-3) & ~stopped & ~ok
        iters = jnp.where(stopped, st.iters, st.iters + 1)
        return k + 1, _IPMState(
            x, s_l, s_u, z_l, z_u, st.done | ok, st.infeas | cert, st.stalled | stall, iters, best
        )

    def cond(carry):
        k, st = carry
        return (k < steps) & ~jnp.all(st.done | st.infeas | st.stalled)

    return jax.lax.while_loop(cond, body, (jnp.int32(0), state))[1]


IPM_STAGES = ((16, 1), (16, 4), (None, 16))
"""Compaction schedule of the interior-point method: (Newton steps, fraction 1/f of the group
still iterated, at least ``IPM_MIN_KEEP``); the last stage runs up to ``ipm_max_iter`` in all.
Measured: the median problem needs 8-16 steps, the slowest about 35."""
IPM_MIN_KEEP = 8
"""Every stage and the crossover keep at least this many problems (all of a smaller group), so a
single scene's robots are all iterated to ``ipm_max_iter``."""


def _ipm_group(g, rows: Rows, x0, j_half0, opts: SolverOptions, band=None) -> QPResult:
    """Mehrotra predictor-corrector on one group of problems (see ``ipm``), in the stages of
    ``IPM_STAGES``: after each, only the problems still running (at most the next fraction of the
    group) are gathered into a smaller batch and iterated, so a few slow problems do not keep the
    whole group iterating."""
    b = x0.shape[0]
    state = _ipm_init(g, rows, x0, opts.tol)
    plan, used = [], 0  # (steps, problems kept) per stage; full-group stages merged into one loop
    for steps, frac in IPM_STAGES:
        steps = opts.ipm_max_iter - used if steps is None else min(steps, opts.ipm_max_iter - used)
        if steps <= 0:
            break
        used += steps
        k = min(b, max(IPM_MIN_KEEP, b // frac))
        if plan and plan[-1][1] == k == b:
            plan[-1] = (plan[-1][0] + steps, b)  # the same iterations, one loop less to compile
        else:
            plan.append((steps, k))
    for steps, k in plan:
        if k >= b:
            state = _ipm_run(g, rows, j_half0, state, steps, opts.tol, band)
            continue
        running = ~(state.done | state.infeas | state.stalled)
        _, idx = jax.lax.top_k(running.astype(jnp.int32), k)  # [k] running problems first
        take = lambda a, idx=idx: a[idx]
        sub = _ipm_run(g, jax.tree.map(take, rows), j_half0[idx], jax.tree.map(take, state),
                       steps, opts.tol, band)  # fmt: skip
        state = jax.tree.map(lambda a, s, idx=idx: a.at[idx].set(s), state, sub)
    # Duals of the active sides only (a side is active where its dual exceeds its slack).
    active = jnp.where(state.z_u > state.s_u, state.z_u, 0.0)
    active = active - jnp.where(state.z_l > state.s_l, state.z_l, 0.0)
    x, y, done, best = state.x, state.z_u - state.z_l, state.done, state.best
    if opts.polish_max_active:
        # Crossover: the exact optimum on the interior point's active set, for the (at most
        # 1/8 of the group) problems the interior point did not certify, gathered.
        k = min(b, max(IPM_MIN_KEEP, b // 8))
        _, idx = jax.lax.top_k((~(done | state.infeas)).astype(jnp.int32), k)
        sub = jax.tree.map(lambda a: a[idx], rows)
        vr = virtual(sub)
        stop = (done | state.infeas)[idx]
        xp, yp, okp, feas = polish(
            g, sub, vr, active[idx], opts.polish_max_active,
            polish_tolerance(opts.tol, x.dtype), opts.polish_refine, skip=stop,
        )  # fmt: skip
        okp = okp & ~stop
        okp = okp & criteria(g, sub, vr, xp, yp, j_half0[idx], opts.tol)[3]
        sub_best = _track(jax.tree.map(lambda a: a[idx], best), xp,
                          jnp.where(feas, 0.0, jnp.inf), opts.tol)  # fmt: skip
        best = jax.tree.map(lambda a, s: a.at[idx].set(s), best, sub_best)
        x = x.at[idx].set(jnp.where(okp[:, None, None], xp, x[idx]))
        y = y.at[idx].set(jnp.where(okp[:, None], yp, y[idx]))
        active = active.at[idx].set(jnp.where(okp[:, None], yp, active[idx]))
        done = done.at[idx].set(done[idx] | okp)
    return _finish(g, rows, x, y, active, done, state.infeas, best, state.iters, j_half0, opts.tol)


def ipm(
    g: np.ndarray,
    rows: Rows,
    x0: jax.Array,
    j_half0: jax.Array,
    opts: SolverOptions,
    band=None,
) -> QPResult:
    """Mehrotra's predictor-corrector interior-point method on the virtual rows, batched.

    Each Newton step solves with ``I + A^T W A`` (eigenvalues >= 1 in the whitened variables):
    with ``band`` (a ``qp.banded.BandedNewton``) as the block tridiagonal system of the B-spline
    basis, which needs float64; without it by factoring the dense matrix with ``qp.dense``, where
    float32 is enough (with separation rows the two axes form one ``2 nz`` system, without them two
    ``nz`` ones). Converged problems are frozen; a problem whose duals diverge along a Farkas ray
    (OSQP's certificate on the normalized duals) stops as infeasible. About 20-30 steps whatever
    the active set, where ADMM needs thousands on the saturated (degenerate) problems of the world
    rows. ``x0`` only seeds the fallback.
    """
    gj = jnp.asarray(g, x0.dtype)
    return _grouped(
        lambda r, x, j: _ipm_group(gj, r, x, j, opts, band), opts.chunk, rows, x0, j_half0
    )
