"""Piecewise polynomials in segment-normalized time (the paper's Eq. (14)-(15), (17)).

Segment ``k`` of a trajectory lasts ``T_k`` seconds and is stored per axis as the coefficients
``c_k = [c_0, ..., c_n]`` of ``f_k(s) = sum_i c_i s^i`` in the *normalized* local time
``s = (t - t_k) / T_k`` in ``[0, 1]``, so ``d^d f / dt^d = T_k^{-d} d^d f / ds^d``. This is the
paper's monomial basis up to a change of variable per segment (the paper writes absolute time);
we chose it because the monomial basis in absolute time is badly conditioned (powers of
``t`` up to ``5^7`` for a 5 s episode), while in ``s`` every coefficient has the units of position.

The numpy helpers build constant matrices (in float64, once per problem structure); the jax ones
evaluate trajectories under ``jit``/``vmap``.
"""

from __future__ import annotations

import math

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "MAX_ORDER",
    "MIN_ORDER",
    "basis",
    "bernstein",
    "eval_matrix",
    "evaluate_pieces",
    "falling",
    "snap_gram",
]

MIN_ORDER = 5
"""Lowest supported polynomial order: start and end position, velocity and acceleration fix six
coefficients of a single segment."""
MAX_ORDER = 7
"""Highest supported polynomial order (the unconstrained minimal-snap optimum is a 7th-order
spline)."""


def falling(i: int, d: int) -> int:
    """``i! / (i - d)!``: the factor ``d^d/ds^d s^i = falling(i, d) s^(i-d)`` (0 when ``d > i``)."""
    return math.perm(i, d) if d <= i else 0


def basis(order: int, s: np.ndarray, derivative: int = 0) -> np.ndarray:
    """``d^derivative/ds^derivative [1, s, ..., s^order]`` at ``s``: ``[len(s), order + 1]``.

    Eq. (15) of the paper (velocity, acceleration, jerk and snap rows) in normalized time.
    """
    s = np.atleast_1d(np.asarray(s, np.float64))  # [M]
    out = np.zeros((s.shape[0], order + 1))
    for i in range(derivative, order + 1):
        out[:, i] = falling(i, derivative) * s ** (i - derivative)
    return out


def bernstein(degree: int) -> np.ndarray:
    """``[degree+1, degree+1]``: monomial coefficients on ``s in [0, 1]`` -> Bernstein
    coefficients, ``b_k = sum_{i<=k} C(k, i) / C(degree, i) a_i``. A polynomial lies in the convex
    hull of its Bernstein coefficients on [0, 1], so bounds on them hold for every ``s``."""
    m = np.zeros((degree + 1, degree + 1))
    for k in range(degree + 1):
        for i in range(k + 1):
            m[k, i] = math.comb(k, i) / math.comb(degree, i)
    return m


def snap_gram(order: int, derivative: int = 4) -> np.ndarray:
    """``H_ij = int_0^1 (d^4 s^i/ds^4)(d^4 s^j/ds^4) ds``: ``[order + 1, order + 1]``.

    Eq. (17) with ``t_{i-1} = 0, t_i = 1``; the cost of a segment of duration ``T`` in seconds is
    ``T^(1 - 2*4) c^T H c``.
    """
    n = order + 1
    h = np.zeros((n, n))
    d = derivative
    for i in range(d, n):
        for j in range(d, n):
            h[i, j] = falling(i, d) * falling(j, d) / (i + j - 2 * d + 1)
    return h


def eval_matrix(
    durations: np.ndarray, t: np.ndarray, order: int, derivative: int = 0
) -> np.ndarray:
    """``[M, K, n+1]``: ``sum_ki E[m, k, i] c[k, i]`` is the ``derivative``-th time derivative at
    ``t[m]`` of the piecewise polynomial with coefficients ``c [K, n+1]`` (numpy; times clamped to
    the ends, a joint belongs to the later segment)."""
    durations = np.asarray(durations, np.float64)
    knots = np.concatenate([[0.0], np.cumsum(durations)])
    tt = np.clip(np.asarray(t, np.float64), 0.0, knots[-1])
    seg = np.clip(np.searchsorted(knots, tt, side="right") - 1, 0, durations.size - 1)
    s = np.clip((tt - knots[seg]) / durations[seg], 0.0, 1.0)
    out = np.zeros((tt.size, durations.size, order + 1))
    out[np.arange(tt.size), seg] = basis(order, s, derivative) / durations[seg, None] ** derivative
    return out


def _locate(durations: jax.Array, t: jax.Array) -> tuple[jax.Array, jax.Array, jax.Array]:
    """Segment index, normalized time and duration of each time.

    ``durations`` ``[..., K]``, ``t`` ``[M]`` -> ``seg`` ``[..., M]`` (int), ``s`` ``[..., M]``,
    ``T`` ``[..., M]``. Times are clamped to ``[0, total]``; a joint belongs to the later segment.
    """
    ends = jnp.cumsum(durations, axis=-1)  # [..., K]
    starts = ends - durations  # [..., K]
    total = ends[..., -1:]  # [..., 1]
    tt = jnp.clip(t, 0.0, total)  # [..., M]
    seg = jnp.sum(tt[..., :, None] >= starts[..., None, 1:], axis=-1)  # [..., M]
    t0 = jnp.take_along_axis(starts, seg, axis=-1)
    dur = jnp.take_along_axis(durations, seg, axis=-1)
    s = jnp.clip((tt - t0) / dur, 0.0, 1.0)
    return seg, s, dur


def evaluate_pieces(
    coeffs: jax.Array, durations: jax.Array, t: jax.Array, derivative: int = 0
) -> jax.Array:
    """Value (or ``derivative``-th time derivative) of a piecewise polynomial at absolute times.

    ``coeffs`` ``[..., K, n+1, D]`` (normalized-time monomial coefficients per segment and axis),
    ``durations`` ``[..., K]``, ``t`` ``[M]`` seconds from the start -> ``[..., M, D]``.
    Times outside ``[0, total]`` are clamped to the ends.
    """
    order = coeffs.shape[-2] - 1
    t = jnp.asarray(t, coeffs.dtype).reshape(-1)
    seg, s, dur = _locate(durations.astype(coeffs.dtype), t)  # [..., M] each
    c = jnp.take_along_axis(coeffs, seg[..., :, None, None], axis=-3)  # [..., M, n+1, D]
    cols = []
    for i in range(order + 1):
        f = falling(i, derivative)
        cols.append(f * s ** (i - derivative) if f else jnp.zeros_like(s))
    b = jnp.stack(cols, axis=-1)  # [..., M, n+1]
    val = jnp.einsum("...mi,...mid->...md", b, c)
    return val / (dur**derivative)[..., None]
