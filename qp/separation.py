"""Keeping the robots of a team apart: buffered-Voronoi rows and a continuous-time certificate.

**Rows** (Zhou et al., RA-L 2017, buffered Voronoi cells, on the front-end polyline). For robot
``i``, sample interval ``[t_s, t_{s+1}]`` and a neighbour ``j`` (one of the ``k`` nearest within
``pair_range``), let ``r = p^_i - p^_j`` be the polyline difference and ``n`` the unit vector of
``r(t_s) + r(t_{s+1})``. At both ends ``t_e`` of the interval robot ``i`` keeps to

    n . (p_i(t_e) - m(t_e)) >= b_e,    m = (p^_i + p^_j) / 2,   b_e = min(D/2 + mu, n . r(t_e) / 2)

and robot ``j`` to the mirrored row (``-n``), so together ``h(t) = n . (p_i - p_j)(t)`` is at least
``D + 2 mu`` at both ends (``D``: the required distance). Between the ends
``|h''| <= 2 sqrt(2) a`` (``a``: the per-axis acceleration bound the dynamics rows guarantee), so
``h >= D + 2 mu - sqrt(2) a dt^2 / 4`` on the whole interval: with ``mu`` at least
``sqrt(2) a dt^2 / 8`` every robot pair keeps ``|p_i - p_j| >= h >= D`` in continuous time. Each row
depends only on waypoints, so every robot's QP stays its own. ``b_e`` never asks for more than the
waypoints keep (``n . r / 2``): where they come closer the row is relaxed to what they keep and
the robot is flagged (``relaxed``).

**Certificate** (``certify``): on a grid of step ``delta``, the same concavity bound with the
acceleration of each segment bounded by its Bernstein control points (or, for a robot whose rows
hold, by the design bound) gives a lower bound of the continuous distance of every pair.
"""

from __future__ import annotations

import math
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from qp.poly import bernstein, eval_matrix, falling

__all__ = ["SeparationRows", "certify", "separation_rows"]

INACTIVE = -1e6
"""Lower bound of an unused separation row (row units): never binding."""


class SeparationRows(NamedTuple):
    """Per robot and sample time: ``L = 2k`` half-planes ``normal . p >= offset`` (absolute m)."""

    normal: jax.Array  # [..., N, J, L, 2] unit normals (zero where not valid)
    offset: jax.Array  # [..., N, J, L] metres
    valid: jax.Array  # [..., N, J, L] bool
    relaxed: jax.Array  # [..., N] bool: some row asks less than the required distance
    crowded: jax.Array  # [..., N] bool: more than k robots within range somewhere


def _norm(v: jax.Array, keepdims: bool = False) -> jax.Array:
    """``|v|`` over the last axis, with a finite gradient at 0 (the diagonal pairs)."""
    return jnp.sqrt(jnp.maximum(jnp.sum(v * v, -1, keepdims=keepdims), 1e-18))


def _unit(v: jax.Array) -> jax.Array:
    n = _norm(v, keepdims=True)
    fallback = jnp.zeros_like(v).at[..., 0].set(1.0)
    return jnp.where(n > 1e-9, v / n, fallback)


def separation_rows(
    poly: jax.Array, k: int, distance: float, margin: float, pair_range: float
) -> SeparationRows:
    """The rows of every robot from the team's polyline at the sample times.

    ``poly`` ``[..., N, J, 2]`` (absolute positions of the front-end polyline at the ``J`` sample
    times); ``k`` neighbours per interval (static, ``<= N - 1``); ``distance`` the required centre
    distance; ``margin`` ``mu`` (per robot); ``pair_range`` the row range. Row ``l < k`` of sample
    ``s`` belongs to interval ``[t_{s-1}, t_s]``, row ``l >= k`` to ``[t_s, t_{s+1}]`` (both
    invalid where the interval does not exist).
    """
    n = poly.shape[-3]
    rel = poly[..., :, None, :, :] - poly[..., None, :, :, :]  # [..., N, N, J, 2] p_i - p_j
    dist = _norm(rel)  # [..., N, N, J]
    near = jnp.minimum(dist[..., :-1], dist[..., 1:])  # [..., N, N, J-1] per interval
    eye = jnp.eye(n, dtype=bool)[:, :, None]
    in_range = (near <= pair_range) & ~eye
    score = jnp.where(in_range, near, jnp.inf)
    score = jnp.swapaxes(score, -1, -2)  # [..., N, J-1, N]
    neg, nbr = jax.lax.top_k(-score, k)  # [..., N, J-1, k] nearest first
    valid = jnp.isfinite(neg)
    crowded = jnp.any(jnp.sum(in_range, -2) > k, -1)  # [..., N]

    def pick(x):  # [..., N, N, J, ...] -> [..., N, J-1, k, 2 ends, ...] for the chosen neighbours
        ends = jnp.stack([x[..., :-1, :], x[..., 1:, :]], -2)  # [..., N, N, J-1, 2, d]
        ends = jnp.moveaxis(ends, -4, -3)  # [..., N, J-1, N, 2, d]
        idx = nbr[..., None, None]
        return jnp.take_along_axis(ends, jnp.broadcast_to(idx, nbr.shape + ends.shape[-2:]), -3)

    r_ends = pick(rel)  # [..., N, J-1, k, 2, 2]
    mid = 0.5 * (poly[..., :, None, :, :] + poly[..., None, :, :, :])
    m_ends = pick(mid)
    normal = _unit(r_ends[..., 0, :] + r_ends[..., 1, :])  # [..., N, J-1, k, 2]
    keep = jnp.einsum("...ed,...d->...e", r_ends, normal) / 2.0  # [..., N, J-1, k, 2]
    want = distance / 2.0 + margin
    half = jnp.minimum(want, keep)
    relaxed = jnp.any(valid[..., None] & (keep < want), axis=(-1, -2, -3))
    offset = jnp.einsum("...ed,...d->...e", m_ends, normal) + half  # [..., N, J-1, k, 2]
    normal = jnp.where(valid[..., None], normal, 0.0)

    # Row l < k at sample s: interval s-1, its end 1; row l >= k: interval s, its end 0.
    off_prev = jnp.concatenate([jnp.full_like(offset[..., :1, :, 1], INACTIVE), offset[..., 1]], -2)
    off_next = jnp.concatenate([offset[..., 0], jnp.full_like(offset[..., :1, :, 0], INACTIVE)], -2)
    nrm_pad = jnp.zeros_like(normal[..., :1, :, :])
    nrm_prev = jnp.concatenate([nrm_pad, normal], -3)
    nrm_next = jnp.concatenate([normal, nrm_pad], -3)
    val_pad = jnp.zeros_like(valid[..., :1, :])
    val_prev = jnp.concatenate([val_pad, valid], -2)
    val_next = jnp.concatenate([valid, val_pad], -2)
    return SeparationRows(
        normal=jnp.concatenate([nrm_prev, nrm_next], -2),  # [..., N, J, 2k, 2]
        offset=jnp.concatenate([off_prev, off_next], -1),  # [..., N, J, 2k]
        valid=jnp.concatenate([val_prev, val_next], -1),
        relaxed=relaxed,
        crowded=crowded,
    )


def _acc_bound(coeffs: jax.Array, durations: np.ndarray) -> jax.Array:
    """Per segment and axis, the largest |Bernstein control point| of the acceleration, an upper
    bound of ``|acc|`` on the segment: ``coeffs [..., K, n+1, 2]`` -> ``[..., K, 2]``."""
    order = coeffs.shape[-2] - 1
    deg = order - 2
    mono = jnp.stack([falling(i + 2, 2) * coeffs[..., i + 2, :] for i in range(deg + 1)], -2)
    ctrl = jnp.einsum("ki,...ia->...ka", jnp.asarray(bernstein(deg), coeffs.dtype), mono)
    scale = jnp.asarray(durations, coeffs.dtype)[:, None] ** 2
    return jnp.max(jnp.abs(ctrl), -2) / scale


def certify(
    coeffs: jax.Array, durations: np.ndarray, delta: float, acc_cap: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """Lower bound of every robot's continuous distance to its nearest teammate.

    ``coeffs [..., N, K, n+1, 2]``; ``durations [K]`` (numpy, the team's segment durations);
    ``delta`` the largest grid step (s; every joint is a grid point, so positions need only be
    continuous); ``acc_cap [..., N]`` an optional per-robot bound on ``|acc|`` per axis (for
    robots whose dynamics rows hold). On each grid interval of length ``h``, ``n . (p_i - p_j)``
    with ``n`` the direction of the summed end differences is at least
    ``min(ends) - |n . (a_i - a_j)|_max h^2 / 8``, and ``|p_i - p_j|`` is at least that. Returns
    the certified bound and the smallest distance on the grid, each ``[..., N]`` (``inf`` alone).
    """
    n = coeffs.shape[-4]
    if n < 2:
        inf = jnp.full(coeffs.shape[:-3], jnp.inf, coeffs.dtype)
        return inf, inf
    durations = np.asarray(durations, np.float64)
    if not (math.isfinite(delta) and delta > 0):
        raise ValueError(f"delta must be a finite number > 0, got {delta!r}")
    # Each segment cut into equal steps of at most delta: every joint is a grid point, so each
    # grid interval lies inside one segment, where the trajectory is a polynomial.
    knots = np.concatenate([[0.0], np.cumsum(durations)])
    cuts = np.ceil(durations / delta - 1e-9).astype(int)  # [K] grid steps per segment
    t = np.concatenate(
        [knots[k] + durations[k] * np.arange(c) / c for k, c in enumerate(cuts)] + [knots[-1:]]
    )  # [M]
    seg = np.repeat(np.arange(durations.size), cuts)  # [M-1] segment of each interval
    step = np.repeat(durations / cuts, cuts)  # [M-1] interval lengths
    ev = jnp.asarray(eval_matrix(durations, t, coeffs.shape[-2] - 1), coeffs.dtype)
    pos = jnp.einsum("mki,...kia->...ma", ev, coeffs)  # [..., N, M, 2]
    acc = _acc_bound(coeffs, durations)  # [..., N, K, 2]
    if acc_cap is not None:
        acc = jnp.minimum(acc, acc_cap[..., None, None])
    a_int = acc[..., seg, :]  # [..., N, M-1, 2]
    rel = pos[..., :, None, :, :] - pos[..., None, :, :, :]  # [..., N, N, M, 2]
    grid = jnp.sqrt(jnp.sum(rel * rel, -1))  # [..., N, N, M]
    nrm = _unit(rel[..., :-1, :] + rel[..., 1:, :])  # [..., N, N, M-1, 2]
    h_ends = jnp.minimum(jnp.sum(rel[..., :-1, :] * nrm, -1), jnp.sum(rel[..., 1:, :] * nrm, -1))
    a_pair = a_int[..., :, None, :, :] + a_int[..., None, :, :, :]  # [..., N, N, M-1, 2]
    lower = h_ends - jnp.sum(jnp.abs(nrm) * a_pair, -1) * jnp.asarray(step**2 / 8.0, coeffs.dtype)
    eye = jnp.eye(n, dtype=bool)[:, :, None]
    lower = jnp.where(eye, jnp.inf, lower)
    grid = jnp.where(eye, jnp.inf, grid)
    return jnp.min(lower, axis=(-1, -2)), jnp.min(grid, axis=(-1, -2))
