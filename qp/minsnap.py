"""Classical minimal snap with the waypoints pinned: a closed-form KKT solve (Eq. (16)-(18)).

With equality constraints only, the minimizer of ``x^T H x`` subject to ``A x = B d`` is a fixed
linear map of the data ``d``: with ``x = X d + N z`` (``qp.structure.reduce``),
``z* = -(N^T H N)^-1 N^T H X d``. We precompute ``L = (I - N (N^T H N)^-1 N^T H) X`` in float64 once
per time allocation, so a solve is one matrix product for any batch, and exactly differentiable.
"""

from __future__ import annotations

import functools

import jax
import jax.numpy as jnp
import numpy as np

from qp.structure import equality_constraints, make_layout, reduce, snap_cost

__all__ = ["minsnap_coeffs", "minsnap_map"]


@functools.lru_cache(maxsize=128)
def minsnap_map(
    step_durations: tuple[float, ...], order: int, continuity: int, stride: int
) -> np.ndarray:
    """``L`` ``[K, n+1, P+4]``: coefficients of the pinned minimal-snap trajectory per unit data."""
    lay = make_layout(step_durations, stride)
    a, b = equality_constraints(lay, order, continuity, pinned=True)
    red = reduce(a, b)
    h = snap_cost(lay, order)
    x, n = red.particular, red.null
    if n.shape[1]:
        nhn = n.T @ h @ n
        x = x - n @ np.linalg.solve(nhn, n.T @ h @ x)
    return x.reshape(lay.num_segments, order + 1, lay.data_size)


def minsnap_coeffs(lmap: np.ndarray, data: jax.Array) -> jax.Array:
    """``data`` ``[..., P+4, 2]`` -> coefficients ``[..., K, n+1, 2]``."""
    return jnp.einsum("kip,...pa->...kia", jnp.asarray(lmap, data.dtype), data)
