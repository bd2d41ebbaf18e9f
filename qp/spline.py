"""The two interpolating baselines of Table V: the front-end polyline and a C2 cubic spline.

Both are returned in the same normalized-time monomial form as the minimal-snap methods (order
``n``, higher coefficients zero), so every method shares ``Trajectory.evaluate`` and the metrics.
"""

from __future__ import annotations

import interpax
import jax
import jax.numpy as jnp
import numpy as np

__all__ = ["cubic_spline_coeffs", "polyline_coeffs"]


def _pad(c: jax.Array, order: int) -> jax.Array:
    """``[..., K, j, 2]`` -> ``[..., K, order + 1, 2]`` with zero higher coefficients."""
    pad = [(0, 0)] * c.ndim
    pad[-2] = (0, order + 1 - c.shape[-2])
    return jnp.pad(c, pad)


def polyline_coeffs(points: jax.Array, order: int) -> jax.Array:
    """ "Original Wpts": straight segments between consecutive joints, linear in time.

    ``points`` ``[..., K+1, 2]`` -> ``[..., K, order + 1, 2]``.
    """
    c = jnp.stack([points[..., :-1, :], points[..., 1:, :] - points[..., :-1, :]], axis=-2)
    return _pad(c, order)


def cubic_spline_coeffs(
    points: jax.Array,
    durations: np.ndarray,
    order: int,
    bc: str,
    start: tuple[jax.Array, jax.Array],
    end: tuple[jax.Array, jax.Array],
) -> jax.Array:
    """C2 cubic spline through the joints (``interpax.CubicSpline``), knots at the joint times.

    ``points`` ``[..., K+1, 2]``, ``durations`` ``[K]`` -> ``[..., K, order + 1, 2]``.
    ``bc``: ``"clamped"`` uses the start/end velocities ``start[0]``, ``end[0]`` (zero by default:
    the robots start and stop at rest); ``"natural"`` the start/end accelerations ``start[1]``,
    ``end[1]``; ``"not-a-knot"`` neither.
    """
    knots = np.concatenate([[0.0], np.cumsum(durations)])
    y = jnp.moveaxis(points, -2, 0)  # [K+1, ..., 2]
    if bc == "clamped":
        bc_type = ((1, start[0]), (1, end[0]))
    elif bc == "natural":
        bc_type = ((2, start[1]), (2, end[1]))
    else:
        bc_type = "not-a-knot"
    spl = interpax.CubicSpline(
        jnp.asarray(knots, points.dtype), y, axis=0, bc_type=bc_type, check=False
    )
    c = spl.c  # [4, K, ..., 2], c[j] multiplies (t - t_k)^(3 - j)
    t = jnp.asarray(durations, points.dtype).reshape((-1,) + (1,) * (c.ndim - 2))  # [K, 1.., 1]
    cs = jnp.stack([c[3 - i] * t**i for i in range(4)], axis=-2)  # [K, ..., 4, 2] in s
    cs = jnp.moveaxis(cs, 0, -3)  # [..., K, 4, 2]
    return _pad(cs, order)
