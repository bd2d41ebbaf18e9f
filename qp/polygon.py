"""Exact Euclidean projection onto a small convex polygon in the plane, batched.

The polygon is a box ``lo <= u <= hi`` intersected with half-planes ``a_l . u >= b_l`` (``a_l``
unit normals; rows with ``valid = False`` are ignored). Written as ``Lt = 4 + L`` lines
``A_c . u >= c_c`` (the box first: x >= lo_x, -x >= -hi_x, y >= lo_y, -y >= -hi_y), the projection
of ``v`` is ``v`` itself, its projection onto one line, or a vertex (two lines); we take the
nearest feasible of these candidates. It is returned with multipliers ``lam_c >= 0`` such that
``w - v = sum_c lam_c A_c`` (the KKT conditions of the projection), which give the dual of every
line. ``support`` evaluates the support function ``max_{u in polygon} d . u`` on the vertices.

The ADMM of ``qp.solvers`` uses this for the position rows at one sample time (both axes), where
the box is the safety zone and the half-planes are the separation rows.
"""

from __future__ import annotations

import itertools

import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["lines", "project", "support"]

FEAS_EPS = 1e-6
"""A candidate is feasible when it violates no line by more than this (row units, relative to
``max(1, |c|)``)."""


def lines(
    lo: jax.Array, hi: jax.Array, a: jax.Array, b: jax.Array, valid: jax.Array
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """The ``Lt`` lines ``A u >= c``: ``A`` ``[..., Lt, 2]``, ``c`` ``[..., Lt]``, ``valid``.

    ``lo, hi`` ``[..., 2]``; ``a`` ``[..., L, 2]``; ``b, valid`` ``[..., L]``.
    """
    dt = lo.dtype
    box_a = jnp.asarray([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], dt)
    box_a = jnp.broadcast_to(box_a, lo.shape[:-1] + (4, 2))
    box_c = jnp.stack([lo[..., 0], -hi[..., 0], lo[..., 1], -hi[..., 1]], -1)
    big = jnp.ones(lo.shape[:-1] + (4,), bool)
    a = jnp.where(valid[..., None], a, 0.0)
    b = jnp.where(valid, b, 0.0)
    return (
        jnp.concatenate([box_a, a], -2),
        jnp.concatenate([box_c, b], -1),
        jnp.concatenate([big, valid], -1),
    )


def _pairs(lt: int) -> tuple[np.ndarray, np.ndarray]:
    """Index pairs of lines that can meet (the box's parallel pairs left out)."""
    pairs = [
        (i, j) for i, j in itertools.combinations(range(lt), 2) if (i, j) not in ((0, 1), (2, 3))
    ]
    return np.array([p[0] for p in pairs]), np.array([p[1] for p in pairs])


def _violation(u: jax.Array, a: jax.Array, c: jax.Array, valid: jax.Array) -> jax.Array:
    """Largest violation of the lines by candidates ``u`` ``[..., M, 2]``: ``[..., M]``."""
    val = jnp.einsum("...md,...ld->...ml", u, a)  # [..., M, Lt]
    gap = (c[..., None, :] - val) / jnp.maximum(1.0, jnp.abs(c))[..., None, :]
    return jnp.max(jnp.where(valid[..., None, :], gap, -jnp.inf), -1)


def _vertices(a: jax.Array, c: jax.Array, valid: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Intersections of every pair of lines: ``[..., P, 2]`` and whether each exists."""
    i, j = _pairs(a.shape[-2])
    ai, aj = a[..., i, :], a[..., j, :]  # [..., P, 2]
    ci, cj = c[..., i], c[..., j]
    det = ai[..., 0] * aj[..., 1] - ai[..., 1] * aj[..., 0]
    ok = valid[..., i] & valid[..., j] & (jnp.abs(det) > 1e-9)
    sd = jnp.where(ok, det, 1.0)
    u = jnp.stack(
        [(ci * aj[..., 1] - cj * ai[..., 1]) / sd, (ai[..., 0] * cj - aj[..., 0] * ci) / sd], -1
    )
    return u, ok


def project(
    v: jax.Array, a: jax.Array, c: jax.Array, valid: jax.Array
) -> tuple[jax.Array, jax.Array]:
    """Projection of ``v`` ``[..., 2]`` onto ``{u: A u >= c}`` and its multipliers ``[..., Lt]``.

    Where the polygon is empty (not the case for the corridor's rows, whose waypoints satisfy them)
    the candidate of least violation is returned.
    """
    av = jnp.einsum("...ld,...d->...l", a, v)  # [..., Lt]
    step = jnp.where(valid, jnp.maximum(c - av, 0.0), 0.0)
    edges = v[..., None, :] + step[..., None] * a  # [..., Lt, 2]
    verts, vok = _vertices(a, c, valid)
    cand = jnp.concatenate([v[..., None, :], edges, verts], -2)  # [..., M, 2]
    exists = jnp.concatenate([jnp.ones(v.shape[:-1] + (1,), bool), valid & (step > 0), vok], -1)
    viol = _violation(cand, a, c, valid)
    dist = jnp.sum((cand - v[..., None, :]) ** 2, -1)
    feasible = exists & (viol <= FEAS_EPS)
    any_feasible = jnp.any(feasible, -1, keepdims=True)
    score = jnp.where(
        any_feasible, jnp.where(feasible, dist, jnp.inf), jnp.where(exists, viol, jnp.inf)
    )
    best = jnp.argmin(score, -1)  # [...]
    w = jnp.take_along_axis(cand, best[..., None, None], -2)[..., 0, :]
    # Multipliers: w - v = sum lam_c A_c on the line(s) of the chosen candidate.
    lt = a.shape[-2]
    i, j = _pairs(lt)
    n_edge = lt
    lam = jnp.zeros(v.shape[:-1] + (lt,), v.dtype)
    is_edge = (best >= 1) & (best <= n_edge)
    e_idx = jnp.clip(best - 1, 0, lt - 1)
    lam_edge = jnp.take_along_axis(step, e_idx[..., None], -1)[..., 0]
    lam = (
        lam
        + jnp.where(is_edge[..., None], jax.nn.one_hot(e_idx, lt, dtype=v.dtype), 0.0)
        * lam_edge[..., None]
    )
    is_vert = best > n_edge
    p_idx = jnp.clip(best - 1 - n_edge, 0, i.size - 1)
    vi, vj = jnp.asarray(i)[p_idx], jnp.asarray(j)[p_idx]
    ai = jnp.take_along_axis(a, vi[..., None, None], -2)[..., 0, :]
    aj = jnp.take_along_axis(a, vj[..., None, None], -2)[..., 0, :]
    dw = w - v
    det = ai[..., 0] * aj[..., 1] - ai[..., 1] * aj[..., 0]
    sd = jnp.where(jnp.abs(det) > 1e-9, det, 1.0)
    li = jnp.maximum((dw[..., 0] * aj[..., 1] - dw[..., 1] * aj[..., 0]) / sd, 0.0)
    lj = jnp.maximum((ai[..., 0] * dw[..., 1] - ai[..., 1] * dw[..., 0]) / sd, 0.0)
    lam_v = (
        jax.nn.one_hot(vi, lt, dtype=v.dtype) * li[..., None]
        + jax.nn.one_hot(vj, lt, dtype=v.dtype) * lj[..., None]
    )
    lam = jnp.where(is_vert[..., None], lam_v, lam)
    return w, lam


def support(d: jax.Array, a: jax.Array, c: jax.Array, valid: jax.Array) -> jax.Array:
    """``max_{A u >= c} d . u`` for directions ``d`` ``[..., 2]``: ``[...]`` (on the vertices; the
    box keeps the polygon bounded). ``-inf`` where the polygon is empty."""
    verts, ok = _vertices(a, c, valid)
    feasible = ok & (_violation(verts, a, c, valid) <= FEAS_EPS)
    val = jnp.einsum("...pd,...d->...p", verts, d)
    return jnp.max(jnp.where(feasible, val, -jnp.inf), -1)
