"""Options of the back-end, one frozen (hashable) dataclass: it is part of the jit cache key."""

from __future__ import annotations

import dataclasses
import math

from qp.poly import MAX_ORDER, MIN_ORDER

__all__ = ["METHODS", "SOLVERS", "SmoothOptions"]

METHODS = ("polyline", "cubic_spline", "min_snap", "min_snap_corridor")
SOLVERS = ("admm", "boxosqp")


@dataclasses.dataclass(frozen=True)
class SmoothOptions:
    """How ``qp.smooth`` turns waypoints into a trajectory. Defaults follow Table IV.

    Every field is static: changing one recompiles. Values are checked by ``validate`` (called by
    ``qp.smooth`` before tracing), which raises ``ValueError`` naming the field.
    """

    order: int = 5
    """Polynomial order n of every segment (Table IV: 5). Supported: 5, 6, 7."""
    continuity: int = 3
    """Highest derivative continuous at the joints. Section III asks for continuous velocity,
    acceleration and jerk, i.e. 3 (the paper gives no number; our choice). Must be in
    ``[2, order - 1]``."""
    stride: int = 1
    """Keep every ``stride``-th waypoint (and always the last) as a segment joint. The corridor
    boxes still follow the full-resolution front-end polyline."""
    sample_interval: float = 0.05
    """r of Table IV, seconds: the corridor and the velocity/acceleration bounds are imposed at
    every multiple of r from 0 to the end (joints included)."""
    half_length: float = 0.1
    """l of Table IV, metres: half-size of the safety-zone box along x (Eq. (19), ``d_safe``)."""
    half_width: float = 0.1
    """w of Table IV, metres: half-size of the safety-zone box along y."""
    v_max: float = 1.0
    """Per-axis speed bound ``|v_x|, |v_y| <= v_max`` (m/s) at the samples. The paper gives no
    value; 1.0 is the world's ``EnvParams.max_speed``. ``inf`` disables it."""
    a_max: float = 1.0
    """Per-axis acceleration bound (m/s^2) at the samples; Table IV's action range [-1, 1].
    ``inf`` disables it."""
    solver: str = "admm"
    """QP solver for ``min_snap_corridor``: ``"admm"`` (OSQP's iteration with one factorization
    shared by the whole batch and a fixed step size; the default, see README for the numbers) or
    ``"boxosqp"`` (jaxopt's BoxOSQP, solved problem by problem with ``lax.map``)."""
    max_iter: int = 1000
    """Iteration cap of the QP solver (Table IV: N = 1000)."""
    tol: float = 1e-3
    """Absolute tolerance on the infinity norms of the primal and dual residuals of the scaled
    reduced QP (BoxOSQP's test). A solve that does not reach it falls back to ``min_snap``."""
    rho: float = 10.0
    """Initial ADMM step size on the scaled problem (each problem then adapts its own, OSQP's rule;
    measured best start of 0.3 .. 30, see README)."""
    sigma: float = 1e-6
    """ADMM proximal regularization of the primal update (OSQP's sigma)."""
    alpha: float = 1.6
    """ADMM over-relaxation (OSQP's alpha), in (0, 2)."""
    check_every: int = 25
    """ADMM runs in chunks of this many iterations and stops after the first chunk where every
    problem of the batch has converged."""
    polish_max_active: int = 16
    """Solution polishing (OSQP's, Stellato et al. 2020 Sec. 4) after every ADMM chunk and after
    BoxOSQP: solve the KKT system on the guessed active set (at most this many rows) and keep the
    result if it certifies optimality. 0 disables it. 16 covered every active-set guess measured
    on 50-segment episodes (typical optimal active sets: 1-7 rows) at half the cost of 24."""
    polish_refine: int = 16
    """Most active-set corrections per polish (each drops one wrong-signed row or adds one violated
    row, then re-solves; the loop stops once every problem of the batch is certified)."""
    boxosqp_stepsize_updates_frequency: int = 50
    """BoxOSQP's ``stepsize_updates_frequency`` (its default 10 stalled on 1 in 10 problems in our
    measurements; 50 converged on all)."""
    boxosqp_eq_qp_solve: str = "cg+jacobi"
    """BoxOSQP's linear solver: ``"cg+jacobi"`` (exact after one step here, since ``G^T G`` is
    diagonal in the QP's variables; measured fastest), ``"cg"`` or ``"lu"``."""
    boxosqp_batch: str = "map"
    """How BoxOSQP runs a batch: ``"map"`` (``lax.map``, one problem at a time) or ``"vmap"``
    (all at once; every member iterates until the slowest stops, about 20x slower on CPU)."""
    spline_bc: str = "clamped"
    """Boundary condition of ``cubic_spline`` (interpax / scipy names): ``"clamped"`` (zero end
    velocities, as the robots start and stop at rest; our choice), ``"natural"`` or
    ``"not-a-knot"``."""

    def validate(self) -> SmoothOptions:
        """Raises ``ValueError`` naming the first bad field; returns ``self``."""

        def bad(name: str, want: str) -> ValueError:
            return ValueError(f"{name} must be {want}, got {getattr(self, name)!r}")

        def is_int(v: object) -> bool:
            return isinstance(v, int) and not isinstance(v, bool)

        if not is_int(self.order) or not MIN_ORDER <= self.order <= MAX_ORDER:
            raise bad("order", f"an int in [{MIN_ORDER}, {MAX_ORDER}]")
        if not is_int(self.continuity) or not 2 <= self.continuity <= self.order - 1:
            raise bad("continuity", f"an int in [2, order - 1 = {self.order - 1}]")
        for name in ("polish_max_active", "polish_refine"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 0:
                raise bad(name, "an int >= 0")
        for name in ("stride", "max_iter", "check_every", "boxosqp_stepsize_updates_frequency"):
            if not is_int(getattr(self, name)) or getattr(self, name) < 1:
                raise bad(name, "an int >= 1")
        for name in ("sample_interval", "half_length", "half_width", "tol", "rho", "sigma"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or not math.isfinite(v) or v <= 0:
                raise bad(name, "a finite number > 0")
        for name in ("v_max", "a_max"):
            v = getattr(self, name)
            if not isinstance(v, int | float) or math.isnan(v) or v <= 0:
                raise bad(name, "a number > 0 (inf allowed)")
        if not isinstance(self.alpha, int | float) or not 0 < self.alpha < 2:
            raise bad("alpha", "in (0, 2)")
        if self.solver not in SOLVERS:
            raise bad("solver", f"one of {SOLVERS}")
        if self.boxosqp_eq_qp_solve not in ("lu", "cg", "cg+jacobi"):
            raise bad("boxosqp_eq_qp_solve", "'lu', 'cg' or 'cg+jacobi'")
        if self.boxosqp_batch not in ("map", "vmap"):
            raise bad("boxosqp_batch", "'map' or 'vmap'")
        if self.spline_bc not in ("clamped", "natural", "not-a-knot"):
            raise bad("spline_bc", "'clamped', 'natural' or 'not-a-knot'")
        return self
