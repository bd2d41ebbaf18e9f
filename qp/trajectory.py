"""The result type of ``qp.smooth``: piecewise polynomials plus a solver report (pytrees)."""

from __future__ import annotations

import dataclasses
import enum

import jax
import jax.numpy as jnp
from flax import struct

from qp.poly import evaluate_pieces

__all__ = ["Reason", "SolveStatus", "Trajectory"]


class Reason(enum.IntEnum):
    """Why a trajectory is what it is (``SolveStatus.reason``)."""

    CONVERGED = 0
    """The QP was solved to tolerance (certified)."""
    MAX_ITER = 1
    """Not certified within ``max_iter``: the best feasible point seen (or, if none, the one of
    least violation) is returned."""
    INFEASIBLE = 2
    """OSQP's primal infeasibility certificate held (no point meets every row): the solver stopped
    early and returned the point of least violation it saw."""
    FIXED_ROW = 3
    """A row the equalities fix (the start or end state, e.g. a start velocity above the bound)
    violates its bound: the problem as posed has no solution."""
    NOT_FINITE = 4
    """The solver produced a non-finite point: the closed-form min_snap is returned."""
    CLOSED_FORM = 5
    """A closed-form method (polyline, cubic spline, min snap): no QP was solved."""


@struct.dataclass
class SolveStatus:
    """How a trajectory was obtained; every field ``[...]`` (one entry per trajectory).

    ``max_violation``, ``feasible`` and ``safe`` are measured on the returned polynomials for every
    method, against the same rows, so a user can see whether, e.g., ``min_snap`` overshoots the
    boxes or the paper's corridor breaks the separation.
    """

    converged: jax.Array  # bool: QP solved to tol, no fixed row violated
    feasible: jax.Array  # bool: every row (fixed rows and separation rows included) within tol
    safe: jax.Array  # bool: certified continuous distance to every teammate >= safe_distance
    fallback: jax.Array  # bool: not the QP's certified solution (see reason)
    reason: jax.Array  # int8: a Reason
    relaxed: jax.Array  # bool: waypoints closer than required, so some separation row asks less
    crowded: jax.Array  # bool: more teammates within range than max_neighbors somewhere
    separation_active: jax.Array  # bool: a separation row binds at the returned point
    iterations: jax.Array  # int32: solver iterations
    primal_residual: jax.Array  # largest row violation of the QP point, in units of each bound
    dual_residual: jax.Array  # relative dual residual of the QP point
    gap: jax.Array  # upper bound of the duality gap relative to half the snap cost
    max_violation: jax.Array  # on the returned polynomials, relative to the bound (0.01 = 1 %)
    infeasible: jax.Array  # bool: reason is INFEASIBLE
    min_separation: jax.Array  # certified lower bound of the continuous distance to the nearest
    # teammate, m (inf without a team or a world)

    @classmethod
    def closed_form(
        cls, violation: jax.Array, tol: float, min_separation: jax.Array, safe_distance: float
    ) -> SolveStatus:
        """Status of a closed-form method."""
        shape = violation.shape
        f = jnp.zeros(shape, jnp.float32)
        b = jnp.zeros(shape, bool)
        return cls(
            converged=jnp.ones(shape, bool),
            feasible=violation <= tol,
            safe=min_separation >= safe_distance,
            fallback=b,
            reason=jnp.full(shape, Reason.CLOSED_FORM, jnp.int8),
            relaxed=b,
            crowded=b,
            separation_active=b,
            iterations=jnp.zeros(shape, jnp.int32),
            primal_residual=f,
            dual_residual=f,
            gap=f,
            max_violation=violation,
            infeasible=b,
            min_separation=min_separation,
        )

    def per_scene(self) -> SolveStatus:
        """The status of each team (reduced over the robot axis, the last one): all robots
        converged / feasible / safe, any fallback / relaxed / crowded / infeasible, the worst
        reason, residuals and violation, the most iterations and the smallest separation."""
        red = {
            "converged": jnp.all, "feasible": jnp.all, "safe": jnp.all, "fallback": jnp.any,
            "relaxed": jnp.any, "crowded": jnp.any, "infeasible": jnp.any,
            "separation_active": jnp.any, "min_separation": jnp.min,
        }  # fmt: skip
        return self.replace(
            **{
                f.name: red.get(f.name, jnp.max)(getattr(self, f.name), axis=-1)
                for f in dataclasses.fields(self)
            }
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
