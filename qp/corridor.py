"""Minimal snap with safety-zone corridors (Section III-B, Eq. (16)-(19)) as a reduced, scaled QP,
with the world's dynamics and the separation between robots when a world is given.

Per axis, the coefficients are ``x = X d + to_x xi`` (``d``: the waypoint data; the equalities,
i.e. start and end position, velocity and acceleration and continuity of derivatives
``0..continuity`` across joints, are eliminated by a fixed null-space basis, so they hold exactly).
For one trajectory (both axes, ``xi = [xi_0, xi_1]``) the QP becomes

    minimize    1/2 |xi|^2                     (snap cost J = j0(d) + |xi|^2, Eq. (16)-(17))
    subject to  l_a(d) <= G xi_a <= u_a(d)     (rows of ``qp.rows``: Eq. (19), the paper's v/a
                                                bounds, the world's action, speed and arena)
                n . (G xi_0, G xi_1)_j >= c    (separation half-planes, ``qp.separation``)

``G`` is shared by every axis, robot and scene (with a fixed time allocation); only the bounds and
the separation normals change, and they are functions of the waypoints. ``build_corridor_qp``
documents the conditioning steps; ``solve_qp`` is the differentiable solution map;
``solve_corridor`` the batched entry used by ``qp.smooth``.
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qp import banded, solvers
from qp import separation as sep_rows
from qp.minsnap import minsnap_map
from qp.options import Limits, SmoothOptions, SolverOptions
from qp.rows import RowKind, RowSet, build_rows
from qp.structure import equality_constraints, make_layout, reduce, snap_cost
from qp.world import WorldModel

__all__ = [
    "ARENA_INSET",
    "CERT_INTERVAL",
    "CorridorQP",
    "CorridorStatus",
    "Static",
    "build_corridor_qp",
    "solve_corridor",
    "solve_qp",
    "violation",
]

ARENA_INSET = 1e-5
"""The QP's arena rows stop this far (m) inside the walls. The world stops a robot's velocity on an
axis where it is past a wall by any amount, so a plan along a wall that float32 rounding put 1e-7
m outside drove the world 1 cm off it. 1e-5 m covers that rounding; an inset of the solver's
whole tolerance on a box row (1e-4 m) left a robot that starts at rest on a wall without a
feasible plan (it cannot leave the wall that fast), 3e-5 m did not."""
CERT_INTERVAL = 0.01
"""Grid step (s) of the continuous-time separation certificate (``qp.separation.certify``)."""


@dataclasses.dataclass(frozen=True, eq=False)
class CorridorQP:
    """The scaled reduced QP of one time allocation, shared by every axis, robot and scene.

    Per axis, in the variables ``xi`` (a fixed linear change of the free coefficients), the rows
    ``l <= G xi <= u`` with ``G^T G = diag(lam)``; the snap cost of the trajectory is
    ``J = j0(d) + |xi|^2`` (``xi = 0``: the minimal-snap trajectory with only the start, end and
    continuity equalities). Kept rows (``m``) come first in ``qp.rows`` order, so the first ``J``
    are the positions at the kept sample times.

    Shapes: ``nz`` variables, ``m`` kept rows, ``F`` rows fixed by the equalities, ``D = P + 4``
    data entries, ``C = K (n + 1)`` coefficients of one axis, ``S`` sample times.
    """

    g: np.ndarray  # [m, nz] kept rows, in units of each row's bound (rows.unit)
    lam: np.ndarray  # [nz] diagonal of G^T G
    rows: RowSet  # all R rows (physical), kept or fixed
    keep: np.ndarray  # [R] bool: the row is in G (not fixed by the equalities)
    part: np.ndarray  # [m, D] value of each kept row at xi = 0 (the particular solution)
    num_pos: int  # J: the first J kept rows are the box rows (positions) at pos_sample
    pos_sample: np.ndarray  # [J] index in ``times`` of each kept position row
    interp: np.ndarray  # [S, P] the front-end polyline at the sample times
    times: np.ndarray  # [S] sample times
    pos_eval: np.ndarray  # [S, C] position at every sample time
    xi0_map: np.ndarray  # [nz, D] warm start: the pinned min_snap solution
    x_map: np.ndarray  # [C, D] particular solution of the equalities
    x_xi: np.ndarray  # [C, nz] coefficients x = x_map d + x_xi xi
    j0_factor: np.ndarray  # [r, D] snap cost J = |j0_factor d|^2 + |xi|^2
    hessian: np.ndarray  # [C, C] snap cost H of one axis (Eq. (16)-(17))
    durations: np.ndarray  # [K] segment durations
    order: int
    limits: Limits

    def kept(self, name: str) -> np.ndarray:
        """A ``RowSet`` field of the kept rows (``half`` ``[2, m]``, the others ``[m, ...]``)."""
        v = getattr(self.rows, name)
        return v[:, self.keep] if name == "half" else v[self.keep]

    @property
    def num_vars(self) -> int:
        return int(self.g.shape[1])

    @property
    def num_rows(self) -> int:
        return int(self.g.shape[0])


@functools.lru_cache(maxsize=64)
def build_corridor_qp(
    step_durations: tuple[float, ...], opts: SmoothOptions, world: WorldModel | None = None
) -> CorridorQP:
    """Builds (once per time allocation, options and world) the reduced, scaled corridor QP.

    Conditioning, each step measured (README): (1) equalities eliminated, ``x = X d + N z``;
    (2) whitening: with ``N^T H N = L L^T`` (Cholesky), ``z = L^-T zeta`` turns the snap cost into
    ``|zeta|^2`` (its Hessian has condition number ~1e9 in ``z``, 1 in ``zeta``); (3) rows in units
    of their own bound (box rows divided by ``l``, the others by their bound), so that a residual
    of 1e-3 means 0.1 % of the bound on every row; (4) a rotation ``zeta = V xi`` with ``V`` the
    eigenvectors of ``G^T G``, which makes ADMM's linear system diagonal for every step size.
    Rows whose value the equalities fix (e.g. the position at the start) are left out of ``G`` and
    checked separately.
    """
    n = opts.order
    lim = Limits.resolve(opts, world)
    lay = make_layout(step_durations, opts.stride)
    a, b = equality_constraints(lay, n, opts.continuity, pinned=False)
    red = reduce(a, b)
    xm, nm = red.particular, red.null  # [C, D], [C, nz]
    h = snap_cost(lay, n)
    c_size = lay.num_segments * (n + 1)
    rows = build_rows(lay, n, opts.sample_interval, (opts.half_length, opts.half_width), lim)

    # Particular solution: the minimal-snap trajectory under the equalities alone, so that the
    # free directions are orthogonal to it in the snap metric (N^T H X = 0: the QP has q = 0 and no
    # large constant to cancel in float32), then whitening: 1/2 J = 1/2 j0(d) + 1/2 |zeta|^2.
    p_raw = nm.T @ h @ nm
    xm = xm - nm @ np.linalg.solve(p_raw, nm.T @ h @ xm)
    chol = np.linalg.cholesky(p_raw)
    to_z = np.linalg.inv(chol).T  # z = to_z zeta
    g_full = rows.eval @ nm @ to_z  # [R, nz] physical units
    norms = np.abs(g_full).max(axis=1)
    keep = norms > 1e-9 * norms.max()  # rows not fixed by the equalities
    g = g_full[keep] / rows.unit[keep, None]
    lam, vec = np.linalg.eigh(g.T @ g)
    g = g @ vec
    to_x = nm @ to_z @ vec  # [C, nz]
    kind = rows.kind[keep]
    box = kind == RowKind.BOX
    num_pos = int(box.sum())
    if not np.all(box[:num_pos]):
        raise AssertionError("box rows must come first")
    sample = np.flatnonzero(rows.kind == RowKind.BOX)  # all box rows, in time order
    pos_sample = np.flatnonzero(keep[sample]).astype(np.int32)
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
        rows=rows,
        keep=keep,
        part=rows.eval[keep] @ xm,
        num_pos=num_pos,
        pos_sample=pos_sample,
        interp=rows.center[sample][:, : lay.num_points],
        times=rows.time[sample],
        pos_eval=rows.eval[sample],
        xi0_map=xi0_map,
        x_map=xm,
        x_xi=to_x,
        j0_factor=j0_factor,
        hessian=h,
        durations=lay.durations,
        order=n,
        limits=lim,
    )


# ----------------------------------------------------------------------------- solve (jax)


@dataclasses.dataclass(frozen=True)
class Static:
    """Hashable description of one corridor problem structure (the jit and custom_vjp key)."""

    step_durations: tuple[float, ...]
    opts: SmoothOptions
    solver: SolverOptions
    world: WorldModel | None
    team: int
    """Robots per team (waypoint axis -3) for the separation rows; 1: none."""

    @property
    def qp(self) -> CorridorQP:
        return build_corridor_qp(self.step_durations, self.opts, self.world)

    @property
    def band(self) -> banded.BandedNewton:
        """The banded Newton system of ``qp`` (``qp.banded``), built once per structure."""
        return _band(self.step_durations, self.opts, self.world)

    @property
    def neighbors(self) -> int:
        """``k``: separation rows per robot and interval (0 without separation)."""
        if not self.qp.limits.separation or self.team < 2:
            return 0
        return min(self.opts.max_neighbors, self.team - 1)

    @property
    def margin(self) -> float:
        """``mu``, per robot (m): the between-sample bound ``sqrt(2) a r^2 / 8`` of
        ``qp.separation`` plus the solver tolerance on a box row (``tol l``) and the certificate's
        own slack at ``CERT_INTERVAL`` (its curvature term and the turn of the normal)."""
        lim = self.qp.limits
        r = max(np.diff(self.qp.times).max(), CERT_INTERVAL)
        a = math.sqrt(2.0) * lim.axis_accel
        v_rel = 2.0 * math.sqrt(2.0) * lim.axis_speed
        cert = a * CERT_INTERVAL**2 / 8 + v_rel**2 * CERT_INTERVAL**2 / (16 * lim.distance)
        return a * r**2 / 8 + self.solver.tol * self.opts.half_length + cert


@functools.lru_cache(maxsize=64)
def _band(
    step_durations: tuple[float, ...], opts: SmoothOptions, world: WorldModel | None
) -> banded.BandedNewton:
    return banded.build(build_corridor_qp(step_durations, opts, world), opts.continuity)


class CorridorStatus(NamedTuple):
    """Per-trajectory solver report, each ``[B]``."""

    converged: jax.Array  # bool: certified to tol (and no fixed row violated)
    iterations: jax.Array  # int32
    primal_residual: jax.Array  # largest row violation of the QP solution, row units
    dual_residual: jax.Array  # relative dual residual
    gap: jax.Array  # bound on the relative duality gap
    infeasible: jax.Array  # bool: OSQP's primal infeasibility certificate held
    fallback: jax.Array  # int8: 0 solution, 1 best feasible point seen, 2 least violation
    fixed_violation: jax.Array  # largest violation of a row fixed by the equalities (row units)
    relaxed: jax.Array  # bool: some separation row asks less than the required distance
    crowded: jax.Array  # bool: more robots within range than max_neighbors
    separation_active: jax.Array  # bool: a separation row binds at the returned point


def _phys_bounds(st: Static, center, half, part, unit, is_box, offset, inset=0.0):
    """Row bounds in row units from physical centres ``[B, 2, R]`` (arena-clipped box rows);
    ``inset`` (m) moves the arena clip inwards (``ARENA_INSET`` for the QP's rows)."""
    lo, hi = center - half, center + half
    lim = st.qp.limits
    if lim.dynamics:
        h = lim.world.arena_half_size
        off = offset[:, :, None]  # [B, 2, 1] positions are relative to the first waypoint
        lo = jnp.where(is_box, jnp.maximum(lo, -h + inset - off), lo)
        hi = jnp.where(is_box, jnp.minimum(hi, h - inset - off), hi)
    return (lo - part) / unit, (hi - part) / unit


def _fixed_violation(st: Static, d: jax.Array, offset: jax.Array) -> jax.Array:
    """Largest violation (row units) of the rows the equalities fix, ``[B]`` (0 if none).

    Their value does not depend on ``xi``: it is the particular solution's."""
    qp = st.qp
    fixed = ~qp.keep
    if not fixed.any():
        return jnp.zeros(d.shape[0], d.dtype)
    dt = d.dtype
    rs = qp.rows
    val = jnp.einsum("fd,bad->baf", jnp.asarray(rs.eval[fixed] @ qp.x_map, dt), d)
    center = jnp.einsum("fd,bad->baf", jnp.asarray(rs.center[fixed], dt), d)
    lb, ub = _phys_bounds(
        st, center, jnp.asarray(rs.half[:, fixed], dt), jnp.zeros_like(val),
        jnp.asarray(rs.unit[fixed], dt), jnp.asarray(rs.kind[fixed] == RowKind.BOX), offset,
    )  # fmt: skip
    val = val / jnp.asarray(rs.unit[fixed], dt)
    return jnp.max(jnp.maximum(jnp.maximum(lb - val, val - ub), 0.0), axis=(-1, -2))


def _forward(st: Static, rows: solvers.Rows, x0: jax.Array, j_half0: jax.Array):
    qp = st.qp
    if qp.num_vars == 0:  # fully determined by the equalities
        b = x0.shape[0]
        u = 2 * qp.num_rows + rows.sep_lb.shape[1] * rows.sep_lb.shape[2]
        z = jnp.zeros(b, x0.dtype)
        return solvers.QPResult(
            x=x0, y=jnp.zeros((b, u), x0.dtype), iterations=jnp.zeros(b, jnp.int32),
            converged=jnp.ones(b, bool), infeasible=jnp.zeros(b, bool),
            fallback=jnp.zeros(b, jnp.int8), primal=z, dual=z, gap=z,
        )  # fmt: skip
    opts = st.solver
    if opts.polish_max_active is None:
        opts = dataclasses.replace(opts, polish_max_active=64 if qp.limits.dynamics else 16)
    name = opts.solver
    if name == "auto":
        name = "ipm" if qp.limits.dynamics else "admm"
    if name == "ipm" and opts.ipm_linear == "banded":
        return _banded_ipm(st, rows, x0, j_half0, opts)
    if name == "ipm":
        return solvers.ipm(qp.g, rows, x0, j_half0, opts)
    if name == "admm":
        return solvers.admm(qp.g, qp.lam, rows, x0, j_half0, opts)
    return solvers.boxosqp(qp.g, rows, x0, j_half0, opts)


def _banded_ipm(st: Static, rows: solvers.Rows, x0, j_half0, opts) -> solvers.QPResult:
    """The interior point with the banded Newton system (``qp.banded``), in float64 whatever the
    caller's dtype (``jax.enable_x64`` for this solve only); the result in ``x0``'s dtype."""
    dt = x0.dtype
    is_float = lambda a: jnp.issubdtype(a.dtype, jnp.floating)  # noqa: E731
    with jax.enable_x64(True):
        up = lambda a: a.astype(jnp.float64) if is_float(a) else a  # noqa: E731
        res = solvers.ipm(st.qp.g, jax.tree.map(up, rows), up(x0), up(j_half0), opts, st.band)
        res = res._replace(iterations=res.iterations.astype(jnp.int32))
        return jax.tree.map(lambda a: a.astype(dt) if is_float(a) else a, res)


@functools.partial(jax.custom_vjp, nondiff_argnums=(0,))
def solve_qp(st: Static, rows: solvers.Rows, x0: jax.Array, j_half0: jax.Array) -> solvers.QPResult:
    """The QP solution map ``rows -> xi`` (``[B, A, nz]``), differentiable in reverse mode.

    ``rows``: the bounds and separation normals (``qp.solvers.Rows``); ``x0 [B, A, nz]`` the warm
    start and ``j_half0 [B]`` half the snap cost at ``xi = 0`` (for the gap test), neither
    differentiated.

    The gradient is the implicit derivative of the KKT system on the active set that the solver
    returns (virtual rows with a non-zero dual): locally the solution solves
    ``min 1/2|xi|^2  s.t.  A_act xi = b_act``, so ``xi = A_act^+ b_act`` and, with
    ``A_act^T = Q R``, ``b_bar = R^-1 Q^T xi_bar`` and ``A_bar = -(nu u^T + b_bar xi^T)`` with
    ``u = (I - Q Q^T) xi_bar`` and ``nu`` the multipliers. ``A_bar`` reaches the separation
    normals; the bounds get ``b_bar``. Exact wherever the active set is locally constant (no
    weakly active rows), whatever the solver's tolerance; at a fallback point it is the
    derivative of the point's own active set.
    """
    return _forward(st, rows, x0, j_half0)


def _solve_qp_fwd(st, rows, x0, j_half0):
    res = _forward(st, rows, x0, j_half0)
    return res, (res.x, res.y, rows)


def _solve_qp_bwd(st, saved, cts):
    x, y, rows = saved
    ct = cts.x  # [B, A, nz]; cotangents of the other outputs are ignored
    dt = ct.dtype
    b, na, nz = ct.shape
    g = jnp.asarray(st.qp.g, dt)
    vr = solvers.virtual(rows)
    up, lo = y > 0, y < 0
    k = min(vr.lo.shape[1], na * nz)
    zero_rows = jax.tree.map(jnp.zeros_like, rows)
    if k == 0:
        return zero_rows, jnp.zeros_like(x), jnp.zeros(b, dt)
    score, idx = jax.lax.top_k(jnp.where(up | lo, jnp.abs(y) + 1.0, 0.0), k)  # [B, k]
    mask = (score > 0).astype(dt)
    a = solvers.active_rows(g, vr, idx)  # [B, k, A nz]
    qm, r, keep = solvers.active_qr(a, mask)
    xf, cf = x.reshape(b, -1), ct.reshape(b, -1)
    qtc = jnp.einsum("bnk,bn->bk", qm, cf)
    b_bar = solvers.solve_upper(r, qtc, transpose=False) * keep  # [B, k]
    u = cf - jnp.einsum("bnk,bk->bn", qm, qtc)
    nu = -solvers.solve_upper(r, jnp.einsum("bnk,bn->bk", qm, xf), transpose=False) * keep
    a_bar = -(nu[..., None] * u[:, None, :] + b_bar[..., None] * xf[:, None, :])  # [B, k, A nz]
    base = jnp.asarray(vr.base)[idx]
    coef_bar = jnp.einsum("bkan,bkn->bka", a_bar.reshape(b, k, na, nz), g[base])  # [B, k, A]
    brow = jnp.arange(b)[:, None]
    u_n = vr.lo.shape[1]
    side = jnp.take_along_axis(up, idx, 1)
    hi_bar = jnp.zeros((b, u_n), dt).at[brow, idx].add(jnp.where(side, b_bar, 0.0))
    lo_bar = jnp.zeros((b, u_n), dt).at[brow, idx].add(jnp.where(side, 0.0, b_bar))
    c_bar = jnp.zeros((b, u_n, na), dt).at[brow, idx].add(coef_bar)
    m = rows.lb.shape[2]
    j, ll = rows.normal.shape[1:3]
    grads = solvers.Rows(
        lb=lo_bar[:, : na * m].reshape(b, na, m),
        ub=hi_bar[:, : na * m].reshape(b, na, m),
        normal=c_bar[:, na * m :].reshape(b, j, ll, na),
        sep_lb=lo_bar[:, na * m :].reshape(b, j, ll),
        valid=np.zeros(rows.valid.shape, jax.dtypes.float0),
    )
    return grads, jnp.zeros_like(x), jnp.zeros(b, dt)


solve_qp.defvjp(_solve_qp_fwd, _solve_qp_bwd)


def _rows(st: Static, d: jax.Array, offset: jax.Array, team_poly: jax.Array | None):
    """Bounds of every trajectory (``d [B, 2, D]`` relative data per axis, ``offset [B, 2]``) and,
    with a team, the separation rows from ``team_poly [S, N, P, 2]`` (absolute waypoints)."""
    qp = st.qp
    dt = d.dtype
    b = d.shape[0]
    center = jnp.einsum("rd,bad->bar", jnp.asarray(qp.kept("center"), dt), d)
    part = jnp.einsum("rd,bad->bar", jnp.asarray(qp.part, dt), d)
    is_box = jnp.asarray(qp.kept("kind") == RowKind.BOX)
    unit = jnp.asarray(qp.kept("unit"), dt)
    lb, ub = _phys_bounds(
        st, center, jnp.asarray(qp.kept("half"), dt), part, unit, is_box, offset,
        inset=ARENA_INSET,
    )  # fmt: skip
    k = st.neighbors
    j = qp.num_pos
    if k == 0:
        z = jnp.zeros((b, j, 0), dt)
        rows = solvers.Rows(lb, ub, jnp.zeros((b, j, 0, 2), dt), z, z.astype(bool))
        return rows, jnp.zeros(b, bool), jnp.zeros(b, bool)
    sr = _separation(st, team_poly)
    flat = lambda a: a.reshape((b,) + a.shape[2:])
    sel = jnp.asarray(qp.pos_sample, jnp.int32)
    normal = flat(sr.normal)[:, sel]  # [B, J, L, 2]
    valid = flat(sr.valid)[:, sel]
    # n . p_abs >= offset_abs with p_abs = offset + part + unit w  =>  n . w >= ...
    base = offset[:, None, None, :] + jnp.swapaxes(part[:, :, :j], 1, 2)[:, :, None, :]
    sep_lb = (flat(sr.offset)[:, sel] - jnp.sum(normal * base, -1)) / st.opts.half_length
    sep_lb = jnp.where(valid, sep_lb, sep_rows.INACTIVE)
    rows = solvers.Rows(lb, ub, normal, sep_lb, valid)
    return rows, flat(sr.relaxed), flat(sr.crowded)


def _separation(st: Static, team_poly: jax.Array) -> sep_rows.SeparationRows:
    """The separation rows of every robot at every sample time (``[S, N, T, ...]``)."""
    qp = st.qp
    lim = qp.limits
    dt = team_poly.dtype
    poly = jnp.einsum("sp,...npa->...nsa", jnp.asarray(qp.interp, dt), team_poly)  # [S, N, T, 2]
    return sep_rows.separation_rows(poly, st.neighbors, lim.distance, st.margin, lim.pair_range)


def solve_corridor(
    st: Static, data: jax.Array, team_poly: jax.Array | None = None
) -> tuple[jax.Array, CorridorStatus]:
    """Solves the corridor QP of every trajectory: ``data`` ``[B, D, 2]`` (absolute waypoints then
    the four boundary states) -> ``(coeffs, status)``; ``team_poly [S, N, P, 2]`` the same
    waypoints grouped in teams (``B = S N``), for the separation rows.

    ``coeffs`` ``[B, K, n+1, 2]`` is the QP solution, or the solver's fallback point where it did
    not converge (``status.fallback``).
    """
    qp = st.qp
    dt = data.dtype
    b, p_n = data.shape[0], data.shape[1] - 4
    # The problem is translation invariant: solve relative to the first waypoint (float32).
    offset = data[:, 0, :]  # [B, 2]
    rel = jnp.concatenate([data[:, :p_n] - offset[:, None], data[:, p_n:]], axis=1)
    d = jnp.swapaxes(rel, -1, -2)  # [B, 2, D]
    rows, relaxed, crowded = _rows(st, d, offset, team_poly)
    x0 = jnp.einsum("nd,bad->ban", jnp.asarray(qp.xi0_map, dt), d)  # [B, 2, nz]
    j_half0 = 0.5 * jnp.sum(jnp.einsum("rd,bad->bar", jnp.asarray(qp.j0_factor, dt), d) ** 2, -1)
    sg = jax.lax.stop_gradient
    if st.neighbors:  # one problem per trajectory (the separation rows couple the axes)
        res = solve_qp(st, rows, sg(x0), sg(j_half0.sum(-1)))
        xi = res.x
        sep_active = jnp.any(res.y[:, 2 * qp.num_rows :] != 0, -1)
        converged, infeasible, fallback = res.converged, res.infeasible, res.fallback
        iterations, primal, dual, gap = res.iterations, res.primal, res.dual, res.gap
    else:  # one problem per axis
        split = lambda a: a.reshape((2 * b, 1) + a.shape[2:])
        axis_rows = solvers.Rows(
            split(rows.lb), split(rows.ub), jnp.zeros((2 * b, qp.num_pos, 0, 1), dt),
            jnp.zeros((2 * b, qp.num_pos, 0), dt), jnp.zeros((2 * b, qp.num_pos, 0), bool),
        )  # fmt: skip
        res = solve_qp(st, axis_rows, sg(split(x0)), sg(j_half0.reshape(-1)))
        xi = res.x.reshape(b, 2, -1)
        pair = lambda a, f: f(a.reshape(b, 2), -1)
        sep_active = jnp.zeros(b, bool)
        converged, infeasible = pair(res.converged, jnp.all), pair(res.infeasible, jnp.any)
        fallback, iterations = pair(res.fallback, jnp.max), pair(res.iterations, jnp.max)
        primal, dual, gap = (pair(a, jnp.max) for a in (res.primal, res.dual, res.gap))
    x = jnp.einsum("cd,bad->bac", jnp.asarray(qp.x_map, dt), d) + jnp.einsum(
        "cn,ban->bac", jnp.asarray(qp.x_xi, dt), xi
    )  # [B, 2, C]
    n1 = qp.order + 1
    coeffs = jnp.swapaxes(x.reshape(b, 2, -1, n1), 1, 3).swapaxes(1, 2)  # [B, K, n+1, 2]
    coeffs = coeffs.at[:, :, 0, :].add(offset[:, None, :])
    fixed = _fixed_violation(st, sg(d), sg(offset))
    status = CorridorStatus(
        converged=converged & (fixed <= st.solver.tol),
        iterations=iterations,
        primal_residual=primal,
        dual_residual=dual,
        gap=gap,
        infeasible=infeasible,
        fallback=fallback,
        fixed_violation=fixed,
        relaxed=relaxed,
        crowded=crowded,
        separation_active=sep_active,
    )
    return coeffs, status


def violation(
    st: Static, coeffs: jax.Array, data: jax.Array, team_poly: jax.Array | None = None
) -> jax.Array:
    """Largest violation of every row by ``coeffs`` ``[B, K, n+1, 2]`` (any method), ``[B]``.

    Measured on the polynomials (all rows, including those the QP leaves out because the
    equalities fix them), relative to each row's bound: 0.01 means 1 % of ``l``, ``w``, the speed or
    acceleration bound beyond it; separation rows (with a team) relative to ``l``.
    """
    qp = st.qp
    dt = coeffs.dtype
    b, p_n = data.shape[0], data.shape[1] - 4
    offset = data[:, 0, :]
    rel = jnp.concatenate([data[:, :p_n] - offset[:, None], data[:, p_n:]], axis=1)
    d = jnp.swapaxes(rel, -1, -2)  # [B, 2, D]
    x = jnp.swapaxes(coeffs.at[:, :, 0, :].add(-offset[:, None, :]), -1, -3).swapaxes(-1, -2)
    x = x.reshape(b, 2, -1)  # [B, 2, C] coefficients relative to the first waypoint
    rs = qp.rows
    vals = jnp.einsum("rc,bac->bar", jnp.asarray(rs.eval, dt), x)
    center = jnp.einsum("rd,bad->bar", jnp.asarray(rs.center, dt), d)
    half = jnp.asarray(rs.half, dt)
    lo, hi = _phys_bounds(
        st, center, half, jnp.zeros_like(vals), 1.0, jnp.asarray(rs.kind == RowKind.BOX), offset
    )
    excess = jnp.maximum(jnp.maximum(lo - vals, vals - hi), 0.0) / half
    worst = jnp.max(excess, axis=(-1, -2))
    if st.neighbors == 0 or team_poly is None:
        return worst
    sr = _separation(st, team_poly)
    pos = jnp.einsum("sc,bac->bsa", jnp.asarray(qp.pos_eval, dt), x) + offset[:, None, :]
    flat = lambda a: a.reshape((b,) + a.shape[2:])
    val = jnp.einsum("bsla,bsa->bsl", flat(sr.normal), pos)
    short = jnp.where(flat(sr.valid), jnp.maximum(flat(sr.offset) - val, 0.0), 0.0)
    return jnp.maximum(worst, jnp.max(short, axis=(-1, -2)) / st.opts.half_length)
