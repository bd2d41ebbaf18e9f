"""The result type of ``qp.smooth``: piecewise polynomials plus a solver report (pytrees)."""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from qp.poly import evaluate_pieces

__all__ = ["SolveStatus", "Trajectory"]


@struct.dataclass
class SolveStatus:
    """How a trajectory was obtained; every field ``[...]`` (one entry per trajectory).

    For the closed-form methods (``polyline``, ``cubic_spline``, ``min_snap``) the solver fields are
    trivial (converged, 0 iterations, zero residuals); ``max_violation`` is measured for every
    method against the same corridor and bounds, so a user can see whether, e.g., ``min_snap``
    overshoots the boxes.
    """

    converged: jax.Array  # bool: QP primal residual and relative duality gap within tol
    iterations: jax.Array  # int32: solver iterations (max over the two axes)
    primal_residual: jax.Array  # |G xi - w|_inf of the scaled QP, in units of each row's bound
    dual_residual: jax.Array  # |xi + G^T y|_inf of the scaled QP (reported only)
    gap: jax.Array  # duality gap relative to the trajectory's snap cost
    max_violation: jax.Array  # on the returned polynomials, relative to the bound (0.01 = 1 %)
    infeasible: jax.Array  # bool: OSQP's primal infeasibility certificate held (QP not solved)
    fallback: jax.Array  # bool: the QP result was replaced by the closed-form min_snap

    @classmethod
    def trivial(cls, shape: tuple[int, ...], violation: jax.Array) -> SolveStatus:
        """Status of a closed-form method."""
        f = jnp.zeros(shape, jnp.float32)
        b = jnp.zeros(shape, bool)
        return cls(
            converged=jnp.ones(shape, bool),
            iterations=jnp.zeros(shape, jnp.int32),
            primal_residual=f,
            dual_residual=f,
            gap=f,
            max_violation=violation,
            infeasible=b,
            fallback=b,
        )


@struct.dataclass
class Trajectory:
    """Piecewise polynomial trajectories (Eq. (14)), batched over any leading dims.

    ``coeffs[..., k, i, a]`` is the coefficient of ``s^i`` of segment ``k`` on axis ``a`` in the
    segment-normalized time ``s = (t - t_k) / durations[..., k]`` (see ``qp.poly``).
    """

    coeffs: jax.Array  # [..., K, n+1, 2]
    durations: jax.Array  # [..., K] seconds
    status: SolveStatus
    method: str = struct.field(pytree_node=False, default="min_snap_corridor")

    @property
    def order(self) -> int:
        return self.coeffs.shape[-2] - 1

    @property
    def num_segments(self) -> int:
        return self.coeffs.shape[-3]

    @property
    def total_duration(self) -> jax.Array:
        """``[...]`` seconds from the first to the last waypoint."""
        return jnp.sum(self.durations, axis=-1)

    @property
    def knots(self) -> jax.Array:
        """``[..., K+1]`` absolute joint times, from 0."""
        z = jnp.zeros(self.durations.shape[:-1] + (1,), self.durations.dtype)
        return jnp.concatenate([z, jnp.cumsum(self.durations, axis=-1)], axis=-1)

    def evaluate(self, t: jax.Array, derivative: int = 0) -> jax.Array:
        """Position (``derivative=0``), velocity, acceleration, jerk or snap (4) at times ``t``.

        ``t`` ``[M]`` absolute seconds from 0 (clamped to ``[0, total_duration]``) ->
        ``[..., M, 2]``. A joint time belongs to the later segment.
        """
        if not isinstance(derivative, int) or not 0 <= derivative <= self.order:
            raise ValueError(f"derivative must be an int in [0, {self.order}], got {derivative!r}")
        return evaluate_pieces(self.coeffs, self.durations, jnp.asarray(t), derivative)
