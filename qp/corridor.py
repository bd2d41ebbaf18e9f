"""Minimal snap with safety-zone corridors (Section III-B, Eq. (16)-(19)) as a reduced, scaled QP.

Per axis, the coefficients are ``x = X d + to_x xi`` (``d``: the waypoint data; the equalities,
i.e. start and end position, velocity and acceleration and continuity of derivatives
``0..continuity`` across joints, are eliminated by a fixed null-space basis, so they hold exactly),
and the paper's QP becomes

    minimize    1/2 |xi|^2                  (snap cost J = j0(d) + |xi|^2, Eq. (16)-(17))
    subject to  l(d) <= G xi <= u(d)        (Eq. (19) and the v/a bounds, at the samples)

where the rows of ``G`` are position (box of half-size l or w around the front-end polyline at that
time), velocity (``|v| <= v_max``) and acceleration (``|a| <= a_max``) at every multiple of ``r``
from 0 to the end, joints included. The two axes are independent QPs with the same matrices, and
with a fixed time allocation every robot of every scene shares ``G``: only ``l, u`` change, and they
are linear in ``d``. ``build_corridor_qp`` documents the conditioning steps; ``solve_qp`` is the
differentiable solution map; ``solve_corridor`` the batched entry used by ``qp.smooth``.
"""

from __future__ import annotations

import dataclasses
import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qp import solvers
from qp.minsnap import minsnap_map
from qp.options import SmoothOptions
from qp.poly import basis
from qp.structure import Layout, equality_constraints, make_layout, reduce, snap_cost

__all__ = [
    "CorridorQP",
    "CorridorStatus",
    "Static",
    "build_corridor_qp",
    "sample_times",
    "solve_corridor",
    "solve_qp",
    "violation",
]


def sample_times(lay: Layout, r: float) -> np.ndarray:
    """Every multiple of ``r`` from 0 to the end (the end itself appended if not a multiple)."""
    total = float(lay.step_times[-1])
    j = int(np.floor(total / r + 1e-9))
    t = np.arange(j + 1) * r
    if total - t[-1] > 1e-9 * max(1.0, total):
        t = np.append(t, total)
    return t


@dataclasses.dataclass(frozen=True, eq=False)
class CorridorQP:
    """The scaled reduced QP of one time allocation, shared by every axis, robot and scene.

    Per axis, in the variables ``xi`` (a fixed linear change of the free coefficients):

        minimize 1/2 |xi|^2   s.t.   l <= G xi <= u,   G^T G = diag(lam),

    and the snap cost of the trajectory is ``J = j0(d) + |xi|^2`` (``xi = 0``: the minimal-snap
    trajectory with only the start, end and continuity equalities).

    Shapes: ``nz`` variables, ``m`` kept sample rows, ``R = 3 J`` sample rows in all, ``D = P + 4``
    data entries, ``C = K (n + 1)`` coefficients of one axis.
    """

    g: np.ndarray  # [m, nz] rows, in units of each row's bound (see row_unit)
    lam: np.ndarray  # [nz] diagonal of G^T G
    bound_map: np.ndarray  # [m, D] l = bound_map d - half_rows[axis], u = ... + half_rows[axis]
    half_rows: np.ndarray  # [2, m] half-widths of the kept rows, in row units, per axis
    xi0_map: np.ndarray  # [nz, D] warm start: the pinned min_snap solution
    x_map: np.ndarray  # [C, D] particular solution of the equalities
    x_xi: np.ndarray  # [C, nz] coefficients x = x_map d + x_xi xi
    j0_factor: np.ndarray  # [r, D] snap cost J = |j0_factor d|^2 + |xi|^2
    eval_rows: np.ndarray  # [R, C] position, velocity, acceleration at every sample, all rows
    center_map: np.ndarray  # [R, D] box centres (zero for velocity and acceleration rows)
    half: np.ndarray  # [2, R] half-widths per axis (l or w; v_max; a_max) in physical units
    row_unit: np.ndarray  # [m] physical size of one row unit (l, v_max or a_max)
    times: np.ndarray  # [J] sample times
    hessian: np.ndarray  # [C, C] snap cost H of one axis (Eq. (16)-(17))
    order: int

    @property
    def num_vars(self) -> int:
        return int(self.g.shape[1])

    @property
    def num_rows(self) -> int:
        return int(self.g.shape[0])


@functools.lru_cache(maxsize=64)
def build_corridor_qp(step_durations: tuple[float, ...], opts: SmoothOptions) -> CorridorQP:
    """Builds (once per time allocation and options) the reduced, scaled corridor QP.

    Conditioning, each step measured (README): (1) equalities eliminated, ``x = X d + N z``;
    (2) whitening: with ``N^T H N = L L^T`` (Cholesky), ``z = L^-T zeta`` turns the snap cost into
    ``|zeta|^2`` (its Hessian has condition number ~1e9 in ``z``, 1 in ``zeta``); (3) rows in units
    of
    their own bound (box rows divided by ``l``, velocity rows by ``v_max``, acceleration rows by
    ``a_max``), so that a residual of 1e-3 means 0.1 % of the bound on every row; (4) a rotation
    ``zeta = V xi`` with ``V`` the eigenvectors of ``G^T G``, which makes ADMM's linear system
    diagonal for every step size ``rho``.
    """
    n = opts.order
    lay = make_layout(step_durations, opts.stride)
    a, b = equality_constraints(lay, n, opts.continuity, pinned=False)
    red = reduce(a, b)
    xm, nm = red.particular, red.null  # [C, D], [C, nz]
    h = snap_cost(lay, n)
    c_size = lay.num_segments * (n + 1)

    # Sample rows (Eq. (19) and the v/a bounds): E x gives p, v, a at the sample times.
    times = sample_times(lay, opts.sample_interval)
    j_n = times.shape[0]
    seg, s = lay.locate(times)
    rows = np.zeros((3, j_n, c_size))
    for d in range(3):
        bas = basis(n, s, d) / lay.durations[seg, None] ** d  # [J, n+1]
        for j, k in enumerate(seg):
            rows[d, j, k * (n + 1) : (k + 1) * (n + 1)] = bas[j]
    eval_rows = rows.reshape(3 * j_n, c_size)  # [R, C]
    # Box centres: the front-end polyline (all waypoints, linear in time) at the sample times.
    eye = np.eye(lay.num_points)
    interp = np.stack([np.interp(times, lay.step_times, eye[i]) for i in range(lay.num_points)], 1)
    center_map = np.zeros((3 * j_n, lay.data_size))
    center_map[:j_n, : lay.num_points] = interp  # [R, D]
    kinds = np.repeat(np.arange(3), j_n)  # 0 position, 1 velocity, 2 acceleration
    half = np.stack(
        [
            np.array([opts.half_length, opts.v_max, opts.a_max])[kinds],
            np.array([opts.half_width, opts.v_max, opts.a_max])[kinds],
        ]
    )  # [2, R]
    unit = np.array([opts.half_length, opts.v_max, opts.a_max])[kinds]  # [R]

    # Particular solution: the minimal-snap trajectory under the equalities alone, so that the
    # free directions are orthogonal to it in the snap metric (N^T H X = 0: the QP has q = 0 and no
    # large constant to cancel in float32), then whitening: 1/2 J = 1/2 j0(d) + 1/2 |zeta|^2.
    p_raw = nm.T @ h @ nm
    xm = xm - nm @ np.linalg.solve(p_raw, nm.T @ h @ xm)
    chol = np.linalg.cholesky(p_raw)
    to_z = np.linalg.inv(chol).T  # z = to_z zeta
    g_full = eval_rows @ nm @ to_z  # [R, nz] physical units
    norms = np.abs(g_full).max(axis=1)
    keep = (norms > 1e-9 * norms.max()) & np.isfinite(unit)  # drop rows fixed by the equalities
    g = g_full[keep] / unit[keep, None]
    lam, vec = np.linalg.eigh(g.T @ g)
    g = g @ vec
    to_x = nm @ to_z @ vec  # [C, nz]
    bound_map = ((center_map - eval_rows @ xm)[keep]) / unit[keep, None]
    half_rows = half[:, keep] / unit[keep]
    # j0(d) = d^T X^T H X d = |F d|^2 with F from the eigen-decomposition (no cancellation).
    ev, eu = np.linalg.eigh(xm.T @ h @ xm)
    pos = ev > 1e-12 * max(ev.max(), 1e-300)
    j0_factor = np.sqrt(ev[pos])[:, None] * eu[:, pos].T

    # Warm start: the pinned min_snap solution satisfies every corridor equality.
    lms = minsnap_map(tuple(step_durations), n, opts.continuity, opts.stride).reshape(c_size, -1)
    xi0_map = vec.T @ chol.T @ nm.T @ (lms - xm)  # inverse of x = X d + to_x xi on ker(A)
    return CorridorQP(
        g=g,
        lam=np.maximum(lam, 0.0),
        bound_map=bound_map,
        half_rows=half_rows,
        xi0_map=xi0_map,
        x_map=xm,
        x_xi=to_x,
        j0_factor=j0_factor,
        eval_rows=eval_rows,
        center_map=center_map,
        half=half,
        row_unit=unit[keep],
        times=times,
        hessian=h,
        order=n,
    )


# ----------------------------------------------------------------------------- solve (jax)


@dataclasses.dataclass(frozen=True)
class Static:
    """Hashable description of one corridor problem structure (the jit and custom_vjp key)."""

    step_durations: tuple[float, ...]
    opts: SmoothOptions

    @property
    def qp(self) -> CorridorQP:
        return build_corridor_qp(self.step_durations, self.opts)


class CorridorStatus(NamedTuple):
    """Per-trajectory solver report, each ``[B]``."""

    converged: jax.Array  # bool: primal residual and relative duality gap within tol
    iterations: jax.Array  # int32
    primal_residual: jax.Array  # |G xi - w|_inf, in units of each row's bound
    dual_residual: jax.Array  # |xi + q + G^T y|_inf (reported, not part of the test)
    gap: jax.Array  # duality gap relative to the snap cost of the trajectory
    infeasible: jax.Array  # bool: OSQP's primal infeasibility certificate holds


def _criteria(
    st: Static,
    q: jax.Array,
    lb: jax.Array,
    ub: jax.Array,
    j_half0: jax.Array,
    x: jax.Array,
    w: jax.Array,
    y: jax.Array,
) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
    """Per-trajectory primal, dual, relative gap and 'done' (problems are (trajectory, axis))."""
    qp = st.qp
    g = jnp.asarray(qp.g, q.dtype)
    rp, rd = solvers.residuals(g, q, x, w, y)
    gp = solvers.gap(g, q, lb, ub, x, y)
    j_half = 0.5 * jnp.sum(x * x, -1) + jnp.sum(q * x, -1) + j_half0  # J / 2 per problem
    rp, rd = rp.reshape(-1, 2).max(-1), rd.reshape(-1, 2).max(-1)
    rel_gap = jnp.abs(gp.reshape(-1, 2).sum(-1)) / jnp.maximum(j_half.reshape(-1, 2).sum(-1), 1e-9)
    tol = st.opts.tol
    finite = jnp.isfinite(x).all(-1).reshape(-1, 2).all(-1)
    done = (rp <= tol) & (rel_gap <= tol) & finite
    return rp, rd, rel_gap, done


def _forward(
    st: Static, q: jax.Array, lb: jax.Array, ub: jax.Array, x0: jax.Array, j_half0: jax.Array
) -> solvers.QPResult:
    qp = st.qp
    if qp.num_vars == 0:  # fully determined by the equalities
        z = jnp.zeros_like(lb)
        return solvers.QPResult(
            x=x0, w=jnp.clip(z, lb, ub), y=z, iterations=jnp.zeros(q.shape[0], jnp.int32), dy=z
        )
    if st.opts.solver == "admm":

        def done_fn(x, w, y):
            return jnp.repeat(_criteria(st, q, lb, ub, j_half0, x, w, y)[3], 2)

        return solvers.admm(qp.g, qp.lam, q, lb, ub, x0, st.opts, done_fn)
    return solvers.boxosqp(qp.g, qp.lam, q, lb, ub, x0, st.opts)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def solve_qp(
    st: Static, q: jax.Array, lb: jax.Array, ub: jax.Array, x0: jax.Array, j_half0: jax.Array
) -> solvers.QPResult:
    """The QP solution map ``(q, l, u) -> xi`` (``[B, nz]``), differentiable in reverse mode.

    ``q, x0`` ``[B, nz]`` (``x0``: warm start, not differentiated), ``lb, ub`` ``[B, m]``,
    ``j_half0`` ``[B]`` (half the snap cost at ``xi = 0``, for the relative-gap test).

    The gradient is the implicit derivative of the KKT system on the active set that the solver
    returns (rows whose slack sits on a bound with a dual of the right sign): locally the solution
    solves ``min 1/2|xi|^2 + q^T xi  s.t.  G_A xi = b_A``, so ``xi = -(I - P_A) q + G_A^+ b_A`` with
    ``P_A`` the projector on the row space of ``G_A`` (``solvers.active_set_vjp``, via QR). Exact
    wherever the active set is locally constant (no weakly active rows), whatever the solver's
    tolerance.
    """
    return _forward(st, q, lb, ub, x0, j_half0)


def _solve_qp_fwd(st, q, lb, ub, x0, j_half0):
    res = _forward(st, q, lb, ub, x0, j_half0)
    return res, (res.w, res.y, lb, ub)


def _solve_qp_bwd(st, saved, cts):
    w, y, lb, ub = saved
    ct = cts.x  # [B, nz]; cotangents of the other outputs are ignored
    dt = ct.dtype
    g = jnp.asarray(st.qp.g, dt)
    m, nz = g.shape
    up = (w >= ub) & (y > 0)
    lo = (w <= lb) & (y < 0)
    act = up | lo
    kmax = min(m, nz)  # at most nz independent active rows
    if kmax == 0:
        zeros = jnp.zeros_like(lb)
        return -ct, zeros, zeros, jnp.zeros_like(ct), jnp.zeros(ct.shape[0], dt)
    score, idx = jax.lax.top_k(jnp.where(act, jnp.abs(y) + 1.0, 0.0), kmax)  # [B, k]
    mask = (score > 0).astype(dt)
    q_bar, s = solvers.active_set_vjp(g, idx, mask, ct)
    b_bar = jnp.zeros_like(lb).at[jnp.arange(lb.shape[0], dtype=idx.dtype)[:, None], idx].add(s)
    u_bar = jnp.where(up, b_bar, 0.0)
    l_bar = jnp.where(lo, b_bar, 0.0)
    return q_bar, l_bar, u_bar, jnp.zeros_like(ct), jnp.zeros(ct.shape[0], dt)


solve_qp.defvjp(_solve_qp_fwd, _solve_qp_bwd)


def solve_corridor(st: Static, data: jax.Array) -> tuple[jax.Array, CorridorStatus]:
    """Solves the corridor QP of every trajectory: ``data`` ``[B, D, 2]`` -> ``(coeffs, status)``.

    ``coeffs`` ``[B, K, n+1, 2]`` is the QP solution (no fallback applied here).
    """
    qp = st.qp
    dt = data.dtype
    b, p_n = data.shape[0], data.shape[1] - 4
    # The problem is translation invariant: solve relative to the first waypoint (float32).
    offset = data[:, :1, :]  # [B, 1, 2]
    rel = jnp.concatenate([data[:, :p_n] - offset, data[:, p_n:]], axis=1)
    d = jnp.swapaxes(rel, -1, -2).reshape(b * 2, -1)  # problems ordered (trajectory, axis)
    half = jnp.asarray(np.tile(qp.half_rows, (b, 1)), dt)  # [2B, m]
    c = d @ jnp.asarray(qp.bound_map.T, dt)
    lb, ub = c - half, c + half
    q = jnp.zeros((b * 2, qp.num_vars), dt)
    x0 = d @ jnp.asarray(qp.xi0_map.T, dt)
    j_half0 = 0.5 * jnp.sum((d @ jnp.asarray(qp.j0_factor.T, dt)) ** 2, -1)
    res = solve_qp(st, q, lb, ub, x0, jax.lax.stop_gradient(j_half0))
    x = d @ jnp.asarray(qp.x_map.T, dt) + res.x @ jnp.asarray(qp.x_xi.T, dt)  # [2B, C]
    n1 = st.opts.order + 1
    coeffs = jnp.swapaxes(x.reshape(b, 2, -1, n1), 1, 3).swapaxes(1, 2)  # [B, K, n+1, 2]
    coeffs = coeffs.at[:, :, 0, :].add(offset)
    sg = jax.lax.stop_gradient
    rp, rd, rel_gap, done = _criteria(
        st, sg(q), sg(lb), sg(ub), sg(j_half0), sg(res.x), sg(res.w), sg(res.y)
    )
    g = jnp.asarray(qp.g, dt)
    infeas = solvers.infeasible(g, sg(lb), sg(ub), sg(res.dy)).reshape(b, 2).any(-1)
    status = CorridorStatus(
        converged=done,
        iterations=res.iterations.reshape(b, 2).max(-1),
        primal_residual=rp,
        dual_residual=rd,
        gap=rel_gap,
        infeasible=infeas & ~done,
    )
    return coeffs, status


def violation(st: Static, coeffs: jax.Array, data: jax.Array) -> jax.Array:
    """Largest violation of the sampled constraints by ``coeffs`` ``[B, K, n+1, 2]``: ``[B]``.

    Measured on the polynomials at every sample (all rows, including those the QP drops because
    the equalities fix them), relative to each row's half-width: 0.01 means 1 % of ``l``, ``w``,
    ``v_max`` or ``a_max`` beyond the bound.
    """
    qp = st.qp
    dt = coeffs.dtype
    x = jnp.swapaxes(coeffs, -1, -3).swapaxes(-1, -2).reshape(coeffs.shape[0], 2, -1)  # [B, 2, C]
    vals = jnp.einsum("rc,bac->bar", jnp.asarray(qp.eval_rows, dt), x)
    center = jnp.einsum("rd,bda->bar", jnp.asarray(qp.center_map, dt), data)
    half = qp.half  # [2, R]
    finite = np.isfinite(half)
    h = jnp.asarray(np.where(finite, half, 1.0), dt)
    excess = jnp.maximum(jnp.abs(vals - center) - h, 0.0) / h
    excess = jnp.where(jnp.asarray(finite), excess, 0.0)
    return excess.max(axis=(-1, -2))
