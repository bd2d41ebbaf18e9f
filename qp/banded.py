"""The interior point's Newton system in the B-spline basis: block tridiagonal, in float64.

Per axis the free directions of the corridor QP (``qp.corridor``: the whitened ``xi``, ``nz`` of
them) span the spline space with zero boundary data, so its *interior B-splines* are a basis with
local support: ``x_xi xi = B c`` with ``c = T xi`` (``T`` ``[nz, nz]``, dense, fixed). In ``c`` a
row of ``G`` touches at most a few consecutive B-splines (``G = G_c T``, ``G_c`` banded) and the
snap cost is ``|xi|^2 = c^T S c`` with ``S = B^T H B`` banded, so the interior point's Newton
matrix becomes

    I + G^T W G = T^T Q T,      Q = S + G_c^T W G_c      (block tridiagonal)

and a Newton step ``T^-1 Q^-1 T^-T r`` costs two fixed ``nz x nz`` products and a scan over blocks
of ``BLOCK`` B-splines per axis (both axes interleaved in one block when separation rows couple
them), instead of building and factoring a dense ``2 nz x 2 nz`` matrix. The work per step grows
linearly with the segments instead of with their cube.

``S`` is ill conditioned (condition number about 2e11 at 50 segments: smooth combinations of
B-splines have almost no snap), which float32 cannot carry: ``qp.corridor`` runs the interior point
with this system in float64 (``jax.enable_x64`` scoped to the solve) and returns its result in the
caller's dtype. ``SolverOptions.ipm_linear="dense"`` keeps the dense float32 factorization
(``qp.dense``) of the whitened matrix instead.
"""

from __future__ import annotations

import dataclasses
import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qp.dense import lower_inverse

__all__ = ["BandedNewton", "Factor", "bspline_design", "build", "factor", "newton_blocks", "solve"]


def bspline_design(x: np.ndarray, knots: np.ndarray, degree: int) -> np.ndarray:
    """Values ``[len(x), len(knots) - degree - 1]`` of every B-spline of ``knots`` at ``x``
    (Cox-de Boor; ``x`` strictly inside the knot span, never on the last knot)."""
    x = np.asarray(x, np.float64)[:, None]
    t = np.asarray(knots, np.float64)
    b = ((t[:-1] <= x) & (x < t[1:])).astype(np.float64)  # degree 0
    for p in range(1, degree + 1):
        n = t.shape[0] - p - 1
        den_l = t[p : p + n] - t[:n]
        den_r = t[p + 1 : p + 1 + n] - t[1 : 1 + n]
        left = np.divide(x - t[:n], den_l, out=np.zeros((x.shape[0], n)), where=den_l > 0)
        right = np.divide(t[p + 1 : p + 1 + n] - x, den_r, out=np.zeros((x.shape[0], n)),
                          where=den_r > 0)  # fmt: skip
        b = left * b[:, :n] + right * b[:, 1 : n + 1]
    return b


def spline_basis(durations: np.ndarray, order: int, continuity: int) -> np.ndarray:
    """Every B-spline of degree ``order`` with ``C^continuity`` joints at the segment ends, as
    normalized-time coefficients per segment (``qp.poly``): ``[K (order + 1), order + 1 + (K - 1)
    mu]`` with ``mu = order - continuity`` (clamped ends, interior knots of multiplicity ``mu``)."""
    k_seg = len(durations)
    n1 = order + 1
    mu = order - continuity
    tau = np.concatenate([[0.0], np.cumsum(np.asarray(durations, np.float64))])
    knots = np.concatenate([[tau[0]] * n1, np.repeat(tau[1:-1], mu), [tau[-1]] * n1])
    s = 0.5 - 0.5 * np.cos(np.pi * (np.arange(n1) + 0.5) / n1)  # Chebyshev points in (0, 1)
    vander = np.vander(s, n1, increasing=True)
    pts = (tau[:-1, None] + s[None, :] * np.asarray(durations)[:, None]).reshape(-1)
    vals = bspline_design(pts, knots, order).reshape(k_seg, n1, -1)  # [K, n1, nb]
    return np.linalg.solve(vander[None], vals).reshape(k_seg * n1, -1)


@dataclasses.dataclass(frozen=True, eq=False)
class BandedNewton:
    """Constants of the block tridiagonal Newton system of one ``CorridorQP`` (numpy float64)."""

    block: int  # B-splines per axis in one block
    num_blocks: int  # nb; the nz interior B-splines are padded to nb * block
    to_c: np.ndarray  # [nz, nz] T: c = T xi
    from_c: np.ndarray  # [nz, nz] T^-1
    groups: np.ndarray  # [nb, R] rows of G whose support starts in block k (m: padding)
    outer: np.ndarray  # [nb, R, 2 block, 2 block] g_r g_r^T of those rows on blocks k, k+1
    snap_diag: np.ndarray  # [nb, block, block] diagonal blocks of S (identity on padding)
    snap_off: np.ndarray  # [nb - 1, block, block] S[block k, block k + 1]

    @property
    def num_vars(self) -> int:
        return int(self.to_c.shape[0])


def build(cq, continuity: int) -> BandedNewton:
    """The banded form of ``cq`` (a ``qp.corridor.CorridorQP`` built with ``continuity``).

    Raises ``ValueError`` if the interior B-splines do not reproduce the QP's free directions or
    the rows are not local (neither happens for the supported orders, continuities and rows; the
    checks guard the construction)."""
    basis = spline_basis(cq.durations, cq.order, continuity)
    inner = basis[:, 3:-3]  # zero start and end position, velocity and acceleration
    nz = cq.num_vars
    if inner.shape[1] != nz:
        raise ValueError(f"{inner.shape[1]} interior B-splines for {nz} free directions")
    to_c = np.linalg.lstsq(inner, cq.x_xi, rcond=None)[0]  # [nz, nz]
    scale = np.abs(cq.x_xi).max()
    if np.abs(inner @ to_c - cq.x_xi).max() > 1e-8 * scale:
        raise ValueError("the interior B-splines do not span the QP's free directions")
    gc = (cq.rows.eval[cq.keep] / cq.rows.unit[cq.keep, None]) @ inner  # [m, nz]
    snap = inner.T @ cq.hessian @ inner  # [nz, nz]
    tiny = 1e-12 * np.abs(gc).max()
    support = np.abs(gc) > tiny
    first = np.argmax(support, 1)
    last = nz - 1 - np.argmax(support[:, ::-1], 1)
    off = np.abs(snap) > 1e-12 * np.abs(snap).max()
    ii, jj = np.nonzero(off)
    width = int(max((last - first).max() + 1, np.abs(ii - jj).max()))
    bs = max(8, width)
    nb = math.ceil(nz / bs)
    size = nb * bs
    gc_pad = np.zeros((gc.shape[0], size + bs))
    gc_pad[:, :nz] = np.where(support, gc, 0.0)
    blk = first // bs
    m = gc.shape[0]
    win = np.stack([gc_pad[r, blk[r] * bs : blk[r] * bs + 2 * bs] for r in range(m)])
    win = np.concatenate([win, np.zeros((1, 2 * bs))])  # row m: padding
    counts = np.bincount(blk, minlength=nb)
    groups = np.full((nb, counts.max()), m)
    for k in range(nb):
        rk = np.flatnonzero(blk == k)
        groups[k, : rk.shape[0]] = rk
    s_pad = np.eye(size)
    s_pad[:nz, :nz] = snap
    blocks = lambda i, j: s_pad[i * bs : (i + 1) * bs, j * bs : (j + 1) * bs]  # noqa: E731
    return BandedNewton(
        block=bs,
        num_blocks=nb,
        to_c=to_c,
        from_c=np.linalg.inv(to_c),
        groups=groups,
        outer=np.einsum("kri,krj->krij", win[groups], win[groups]),
        snap_diag=np.stack([blocks(k, k) for k in range(nb)]),
        snap_off=np.stack([blocks(k, k + 1) for k in range(nb - 1)]),
    )


class Factor(NamedTuple):
    """``Q = L L^T`` block by block: ``L``'s sub-diagonal blocks and its diagonal blocks'
    inverses."""

    sub: jax.Array  # [nb - 1, B, n, n] L[k + 1, k]
    inv_diag: jax.Array  # [nb, B, n, n] L[k, k]^-1


def _windows(band: BandedNewton, w: jax.Array) -> jax.Array:
    """``sum_r w_r g_r g_r^T`` over the rows starting in each block, on blocks (k, k + 1):
    ``w [B, m]`` -> ``[B, nb, 2 block, 2 block]``."""
    wp = jnp.concatenate([w, jnp.zeros_like(w[:, :1])], 1)[:, band.groups]  # [B, nb, R]
    return jnp.einsum("bkr,krij->bkij", wp, jnp.asarray(band.outer, w.dtype))


def _split(band: BandedNewton, win: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Windows ``[B, nb, 2n, 2n]`` -> diagonal ``[B, nb, n, n]`` and upper ``[B, nb - 1, n, n]``
    blocks of their sum."""
    n = band.block
    diag = win[:, :, :n, :n].at[:, 1:].add(win[:, :-1, n:, n:])
    return diag, win[:, :-1, :n, n:]


def newton_blocks(
    band: BandedNewton, w_ax: jax.Array, w_xy: jax.Array | None
) -> tuple[jax.Array, jax.Array]:
    """Blocks of ``Q = S + G_c^T W G_c``: diagonal ``[B, nb, A n, A n]`` and upper ``[B, nb - 1,
    A n, A n]``, the axes interleaved per block (``[c_0 of block k, c_1 of block k]``).

    ``w_ax [B, A, m]``: each axis row's weight, the separation rows' ``n_a^2`` terms folded onto
    their position rows; ``w_xy [B, m]``: their ``n_0 n_1`` terms (``None``: one axis, or no
    coupling)."""
    dt = w_ax.dtype
    sd, so = jnp.asarray(band.snap_diag, dt), jnp.asarray(band.snap_off, dt)
    parts = [_split(band, _windows(band, w_ax[:, a])) for a in range(w_ax.shape[1])]
    parts = [(d + sd, o + so) for d, o in parts]
    if w_ax.shape[1] == 1:
        return parts[0]
    (d0, o0), (d1, o1) = parts
    if w_xy is None:
        dc, oc = jnp.zeros_like(d0), jnp.zeros_like(o0)
    else:
        dc, oc = _split(band, _windows(band, w_xy))
    cat = jnp.concatenate
    diag = cat([cat([d0, dc], -1), cat([jnp.swapaxes(dc, -1, -2), d1], -1)], -2)
    # Q[c_1 of block k, c_0 of block k + 1] = W_xy[k][n:, :n]^T = W_xy[k][:n, n:] = oc.
    upper = cat([cat([o0, oc], -1), cat([oc, o1], -1)], -2)
    return diag, upper


def factor(diag: jax.Array, upper: jax.Array) -> Factor:
    """Block Cholesky of the block tridiagonal ``Q`` (``newton_blocks``), a scan over the blocks:
    ``L[k, k-1] = Q[k-1, k]^T L[k-1, k-1]^-T``, ``L[k, k] = chol(Q[k, k] - L[k, k-1] L[k, k-1]^T)``.
    A non-positive-definite block gives NaN (the interior point flags a stalled step)."""
    inv0 = lower_inverse(jnp.linalg.cholesky(diag[:, 0]))

    def step(inv_prev, xs):
        d, o = xs
        sub = jnp.einsum("bji,bkj->bik", o, inv_prev)
        inv = lower_inverse(jnp.linalg.cholesky(d - jnp.einsum("bik,bjk->bij", sub, sub)))
        return inv, (sub, inv)

    _, (subs, invs) = jax.lax.scan(
        step, inv0, (jnp.swapaxes(diag[:, 1:], 0, 1), jnp.swapaxes(upper, 0, 1))
    )
    return Factor(subs, jnp.concatenate([inv0[None], invs], 0))


def solve(band: BandedNewton, f: Factor, rhs: jax.Array) -> jax.Array:
    """``(I + G^T W G)^-1 rhs = T^-1 Q^-1 T^-T rhs`` for ``rhs [B, A, nz]``."""
    b, na, nz = rhs.shape
    n, nb = band.block, band.num_blocks
    dt = rhs.dtype
    from_c = jnp.asarray(band.from_c, dt)
    r = jnp.einsum("ji,baj->bai", from_c, rhs)
    r = jnp.pad(r, ((0, 0), (0, 0), (0, nb * n - nz))).reshape(b, na, nb, n)
    r = jnp.moveaxis(r, 2, 0).reshape(nb, b, na * n)  # [nb, B, A n]
    mv = lambda a, v: jnp.einsum("bij,bj->bi", a, v)  # noqa: E731
    mtv = lambda a, v: jnp.einsum("bji,bj->bi", a, v)  # noqa: E731
    y0 = mv(f.inv_diag[0], r[0])

    def forward(y, xs):
        sub, inv, rk = xs
        yk = mv(inv, rk - mv(sub, y))
        return yk, yk

    _, ys = jax.lax.scan(forward, y0, (f.sub, f.inv_diag[1:], r[1:]))
    ys = jnp.concatenate([y0[None], ys], 0)
    xl = mtv(f.inv_diag[-1], ys[-1])

    def backward(x, xs):
        sub, inv, yk = xs
        xk = mtv(inv, yk - mtv(sub, x))
        return xk, xk

    _, xs = jax.lax.scan(backward, xl, (f.sub, f.inv_diag[:-1], ys[:-1]), reverse=True)
    c = jnp.concatenate([xs, xl[None]], 0).reshape(nb, b, na, n)
    c = jnp.moveaxis(c, 0, 2).reshape(b, na, nb * n)[:, :, :nz]
    return jnp.einsum("ij,baj->bai", from_c, c)
