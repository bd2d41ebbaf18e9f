"""Options of the back-end: the problem (``SmoothOptions``) and the solver (``SolverOptions``).

Both are frozen (hashable) dataclasses and part of the jit cache key. ``split_overrides`` routes
``qp.smooth``'s keyword overrides to the one that has the field. ``Limits`` is what the problem
options and the world (``qp.world.WorldModel``) together impose, checked for contradictions.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

from qp.poly import MAX_ORDER, MIN_ORDER
from qp.world import WorldModel

__all__ = ["METHODS", "SOLVERS", "Limits", "SmoothOptions", "SolverOptions", "split_overrides"]

METHODS = ("polyline", "cubic_spline", "min_snap", "min_snap_corridor")
SOLVERS = ("auto", "ipm", "admm", "boxosqp")


def _is_int(v: object) -> bool:
    return isinstance(v, int) and not isinstance(v, bool)


def _bad(obj: object, name: str, want: str) -> ValueError:
    return ValueError(f"{name} must be {want}, got {getattr(obj, name)!r}")


def _number(v: object) -> bool:
    return isinstance(v, int | float) and not isinstance(v, bool)


@dataclasses.dataclass(frozen=True)
class SmoothOptions:
    """What ``qp.smooth`` solves. Defaults follow Table IV; the world rows apply with a world.

    Without ``world``, ``min_snap_corridor`` is the paper's QP (Eq. (16)-(19)). With ``world`` (an
    ``envs.EnvParams``) it also keeps every plan drivable in that world (``dynamics``) and the
    robots of each team (waypoint axis -3) apart (``separation``); ``dynamics=False,
    separation=False`` gives the paper's QP again. Values are checked by ``validate`` before
    tracing; ``ValueError`` names the field.
    """

    order: int = 5
    """Polynomial order n of every segment (Table IV: 5). Supported: 5, 6, 7."""
    continuity: int = 3
    """Highest derivative continuous at the joints, in ``[3, order - 1]``. Section III asks for
    continuous velocity, acceleration and jerk (3). With 2, every C2 cubic spline has zero snap, so
    the snap cost has a null space and the problem no unique solution: rejected."""
    stride: int = 1
    """Keep every ``stride``-th waypoint (and always the last) as a segment joint. The corridor
    boxes still follow the full-resolution front-end polyline."""
    sample_interval: float = 0.05
    """r of Table IV, seconds: boxes (and the paper's v/a bounds) at every multiple of r from 0 to
    the end (joints included); also the spacing of the separation rows."""
    half_length: float = 0.1
    """l of Table IV, metres: half-size of the safety-zone box along x (Eq. (19), ``d_safe``)."""
    half_width: float = 0.1
    """w of Table IV, metres: half-size of the safety-zone box along y."""
    v_max: float | None = None
    """The paper's per-axis speed bound at the samples, m/s. ``None``: 1.0 (the world's default
    ``max_speed``) without the world's dynamics rows, none with them (they replace it). ``inf``
    disables it."""
    a_max: float | None = None
    """The paper's per-axis acceleration bound at the samples, m/s^2 (Table IV's action range).
    ``None``: 1.0 without the world's dynamics rows, none with them. ``inf`` disables it."""
    dynamics: bool = True
    """With a world: every plan drivable there. Per axis ``|acc + (damping/dt) vel| <= accel_limit``
    for all t (Bernstein control points of each segment) and the same action of the world's
    discrete step at every step (exact); speed rows where the damping does not already bound the
    speed; box rows clipped to the arena. Ignored without a world."""
    separation: bool = True
    """With a world: buffered-Voronoi rows keep the robots of each team (axis -3 of the waypoints)
    ``safe_distance + separation_margin`` apart in continuous time. Needs ``dynamics`` (its
    between-sample bound uses the acceleration bound those rows guarantee). Ignored without a
    world or for a single robot."""
    separation_margin: float = 0.0
    """Extra distance beyond the world's ``safe_distance``, metres, >= 0."""
    separation_range: float | None = None
    """Pairs whose waypoints are farther apart than this (m) at both ends of a sample interval get
    no row there. ``None``: the farthest apart two boxes can bring robots within the required
    distance (so no row that could bind is left out)."""
    max_neighbors: int = 4
    """Separation rows for at most this many nearest robots per robot and sample interval (a static
    size); more within range are flagged (``SolveStatus.crowded``)."""
    accel_limit: float | None = None
    """Per-axis action bound of the plan, m/s^2, at most the world's ``max_accel`` (default)."""
    speed_limit: float | None = None
    """Speed bound of the plan, m/s, at most the world's ``max_speed`` (default). Imposed per axis
    as ``speed_limit / sqrt(2)`` (a square inside the world's disc), only where the damping does
    not already keep the speed below it."""
    spline_bc: str = "clamped"
    """Boundary condition of ``cubic_spline`` (interpax / scipy names): ``"clamped"`` (zero end
    velocities, as the robots start and stop at rest; our choice), ``"natural"`` or
    ``"not-a-knot"``."""

    def validate(self, world: WorldModel | None = None) -> SmoothOptions:
        """Raises ``ValueError`` naming the first bad field (also one that contradicts ``world``);
        returns ``self``."""
        if not _is_int(self.order) or not MIN_ORDER <= self.order <= MAX_ORDER:
            raise _bad(self, "order", f"an int in [{MIN_ORDER}, {MAX_ORDER}]")
        if not _is_int(self.continuity) or not 3 <= self.continuity <= self.order - 1:
            raise _bad(
                self,
                "continuity",
                f"an int in [3, order - 1 = {self.order - 1}] (with 2 the snap cost is singular: "
                "C2 cubic splines have zero snap)",
            )
        if not _is_int(self.stride) or self.stride < 1:
            raise _bad(self, "stride", "an int >= 1")
        if not _is_int(self.max_neighbors) or self.max_neighbors < 1:
            raise _bad(self, "max_neighbors", "an int >= 1")
        for name in ("sample_interval", "half_length", "half_width"):
            v = getattr(self, name)
            if not _number(v) or not math.isfinite(v) or v <= 0:
                raise _bad(self, name, "a finite number > 0")
        for name in ("v_max", "a_max"):
            v = getattr(self, name)
            if v is not None and (not _number(v) or math.isnan(v) or v <= 0):
                raise _bad(self, name, "None or a number > 0 (inf allowed)")
        for name in ("dynamics", "separation"):
            if not isinstance(getattr(self, name), bool):
                raise _bad(self, name, "a bool")
        v = self.separation_margin
        if not _number(v) or not math.isfinite(v) or v < 0:
            raise _bad(
                self,
                "separation_margin",
                "a finite number >= 0 (a negative margin would let the robots closer than the "
                "world's safe_distance)",
            )
        for name in ("separation_range", "accel_limit", "speed_limit"):
            v = getattr(self, name)
            if v is not None and (not _number(v) or not math.isfinite(v) or v <= 0):
                raise _bad(self, name, "None or a finite number > 0")
        if self.spline_bc not in ("clamped", "natural", "not-a-knot"):
            raise _bad(self, "spline_bc", "'clamped', 'natural' or 'not-a-knot'")
        if world is not None:
            Limits.resolve(self, world)
        return self


@dataclasses.dataclass(frozen=True)
class SolverOptions:
    """How the corridor QP is solved (``min_snap_corridor`` only). Checked by ``validate``."""

    solver: str = "auto"
    """``"ipm"`` (a batched primal-dual interior-point method), ``"admm"`` (OSQP's iteration with
    one factorization shared by the whole batch, the separation rows handled by an exact
    projection per sample), ``"boxosqp"`` (jaxopt's BoxOSQP on the explicit rows, problem by
    problem with ``lax.map``) or ``"auto"`` (the default): ``"ipm"`` with the world's rows, whose
    saturated action bounds make the QP degenerate (ADMM then needs thousands of iterations),
    ``"admm"`` for the paper's QP (about 25 iterations and a polish; measured, see README)."""
    max_iter: int = 1000
    """Iteration cap of ADMM and BoxOSQP (Table IV: N = 1000)."""
    ipm_max_iter: int = 60
    """Newton-step cap of the interior-point method."""
    ipm_linear: str = "banded"
    """The interior point's Newton system: ``"banded"`` (the default: block tridiagonal in the
    B-spline basis, ``qp.banded``; the interior point then runs in float64, scoped to the solve,
    and returns the caller's dtype) or ``"dense"`` (the dense whitened matrix factored in the
    caller's dtype, ``qp.dense``). Measured in ``docs/speed.md``: the banded system is faster and,
    in float64, converges on more problems."""
    tol: float = 1e-3
    """Tolerance, in units of each row's bound, on the primal residual, the dual residual
    (relative) and the relative gap of the scaled QP; also the slack of ``SolveStatus.feasible``."""
    rho: float = 10.0
    """Initial ADMM step size on the scaled problem (each problem then adapts its own, OSQP's
    rule)."""
    sigma: float = 1e-6
    """ADMM proximal regularization of the primal update (OSQP's sigma)."""
    alpha: float = 1.6
    """ADMM over-relaxation (OSQP's alpha), in (0, 2)."""
    check_every: int = 25
    """ADMM runs in chunks of this many iterations; after each, converged problems are frozen,
    infeasible ones stop, and the loop ends once every problem has stopped."""
    chunk: int = 64
    """ADMM solves the batch in groups of at most this many trajectories (``lax.map``), so one slow
    problem holds back only its group. 0: the whole batch at once."""
    polish_max_active: int | None = None
    """Solution polishing (OSQP's, Stellato et al. 2020 Sec. 4) after every ADMM chunk and after
    BoxOSQP: the KKT system on the guessed active set (at most this many rows) is solved and kept
    if it certifies optimality. 0 disables it. ``None``: 16 for the paper's QP (its active sets
    measured on 50-segment episodes: 1-7 rows), 64 with the world's rows (saturated action rows
    make large active sets)."""
    polish_refine: int = 16
    """Most active-set corrections per polish (each drops one wrong-signed row or adds one violated
    row, then re-solves; the loop stops once every problem of the batch is certified)."""
    boxosqp_stepsize_updates_frequency: int = 50
    """BoxOSQP's ``stepsize_updates_frequency`` (its default 10 stalled on 1 in 10 problems in our
    measurements; 50 converged on all)."""
    boxosqp_eq_qp_solve: str = "cg+jacobi"
    """BoxOSQP's linear solver: ``"cg+jacobi"``, ``"cg"`` or ``"lu"``."""
    boxosqp_batch: str = "map"
    """How BoxOSQP runs a batch: ``"map"`` (``lax.map``, one problem at a time) or ``"vmap"`` (all
    at once; every member iterates until the slowest stops)."""

    def validate(self) -> SolverOptions:
        """Raises ``ValueError`` naming the first bad field; returns ``self``."""
        for name in ("polish_refine", "chunk"):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 0:
                raise _bad(self, name, "an int >= 0")
        k = self.polish_max_active
        if k is not None and (not _is_int(k) or k < 0):
            raise _bad(self, "polish_max_active", "None or an int >= 0")
        for name in (
            "max_iter",
            "ipm_max_iter",
            "check_every",
            "boxosqp_stepsize_updates_frequency",
        ):
            if not _is_int(getattr(self, name)) or getattr(self, name) < 1:
                raise _bad(self, name, "an int >= 1")
        for name in ("tol", "rho", "sigma"):
            v = getattr(self, name)
            if not _number(v) or not math.isfinite(v) or v <= 0:
                raise _bad(self, name, "a finite number > 0")
        if not _number(self.alpha) or not 0 < self.alpha < 2:
            raise _bad(self, "alpha", "in (0, 2)")
        if self.solver not in SOLVERS:
            raise _bad(self, "solver", f"one of {SOLVERS}")
        if self.boxosqp_eq_qp_solve not in ("lu", "cg", "cg+jacobi"):
            raise _bad(self, "boxosqp_eq_qp_solve", "'lu', 'cg' or 'cg+jacobi'")
        if self.ipm_linear not in ("banded", "dense"):
            raise _bad(self, "ipm_linear", "'banded' or 'dense'")
        if self.boxosqp_batch not in ("map", "vmap"):
            raise _bad(self, "boxosqp_batch", "'map' or 'vmap'")
        return self


def split_overrides(
    problem: SmoothOptions | None = None,
    solver: SolverOptions | None = None,
    /,
    **overrides: Any,
) -> tuple[SmoothOptions, SolverOptions]:
    """Applies keyword overrides to whichever of the two option sets has the field.

    Raises ``TypeError`` for option objects of the wrong type and ``ValueError`` naming an unknown
    key (listing the valid ones) or the first bad value.
    """
    problem = SmoothOptions() if problem is None else problem
    solver = SolverOptions() if solver is None else solver
    if not isinstance(problem, SmoothOptions):
        raise TypeError(f"options must be a qp.SmoothOptions, got {type(problem).__name__}")
    if not isinstance(solver, SolverOptions):
        raise TypeError(f"solver_options must be a qp.SolverOptions, got {type(solver).__name__}")
    p_fields = {f.name for f in dataclasses.fields(SmoothOptions)}
    s_fields = {f.name for f in dataclasses.fields(SolverOptions)}
    for k in overrides:
        if k not in p_fields | s_fields:
            raise ValueError(
                f"unknown option {k!r}; problem options: {sorted(p_fields)}; "
                f"solver options: {sorted(s_fields)}"
            )
    problem = dataclasses.replace(problem, **{k: v for k, v in overrides.items() if k in p_fields})
    solver = dataclasses.replace(solver, **{k: v for k, v in overrides.items() if k in s_fields})
    return problem.validate(), solver.validate()


@dataclasses.dataclass(frozen=True)
class Limits:
    """The bounds one problem imposes: the options resolved against the world (or none).

    Built by ``resolve``, which raises ``ValueError`` naming an option that contradicts the world.
    """

    v_max: float
    """Paper's sampled per-axis speed bound (``inf``: none)."""
    a_max: float
    """Paper's sampled per-axis acceleration bound (``inf``: none)."""
    dynamics: bool
    """World rows on (dynamics, speed, arena)."""
    separation: bool
    """Separation rows on (needs ``dynamics``)."""
    world: WorldModel | None
    """The world (``None``: the paper's QP)."""
    accel: float
    """Per-axis action bound of the plan, m/s^2."""
    axis_speed: float
    """Per-axis speed bound every drivable plan keeps, m/s: ``min(speed / sqrt 2, accel dt /
    damping)`` (the second is implied by the action rows for a robot starting slower)."""
    speed_rows: bool
    """Whether the per-axis speed needs its own rows (the damping does not already bound it)."""
    axis_accel: float
    """Per-axis bound on ``|acc|`` every drivable plan keeps: ``accel + (damping/dt) axis_speed``
    (m/s^2); the between-sample bound of the separation rows."""
    distance: float
    """Required centre distance between robots, m: ``safe_distance + separation_margin``."""
    pair_range: float
    """Pairs farther apart than this get no separation row, m."""

    @classmethod
    def resolve(cls, opts: SmoothOptions, world: WorldModel | None) -> Limits:
        """Limits of ``opts`` in ``world``; ``ValueError`` names a contradicting option."""
        dyn = world is not None and opts.dynamics
        sep = world is not None and opts.separation
        if sep and not dyn:
            raise ValueError(
                "separation=True needs dynamics=True: its between-sample guarantee uses the "
                "acceleration bound the dynamics rows impose"
            )
        default = math.inf if dyn else 1.0
        v_max = default if opts.v_max is None else float(opts.v_max)
        a_max = default if opts.a_max is None else float(opts.a_max)
        if world is None:
            return cls(v_max, a_max, False, False, None, math.inf, math.inf, False, math.inf, 0, 0)
        accel = world.max_accel if opts.accel_limit is None else float(opts.accel_limit)
        speed = world.max_speed if opts.speed_limit is None else float(opts.speed_limit)
        if accel > world.max_accel * (1 + 1e-12):
            raise ValueError(
                f"accel_limit={accel} exceeds the world's max_accel={world.max_accel}; must be "
                f"in (0, {world.max_accel}]"
            )
        if speed > world.max_speed * (1 + 1e-12):
            raise ValueError(
                f"speed_limit={speed} exceeds the world's max_speed={world.max_speed}; must be "
                f"in (0, {world.max_speed}]"
            )
        implied = accel * world.dt / world.damping if world.damping > 0 else math.inf
        square = speed / math.sqrt(2.0)
        axis_speed = min(square, implied)
        distance = world.safe_distance + opts.separation_margin
        reach = math.hypot(opts.half_length, opts.half_width)
        auto_range = distance + 2.0 * reach + 0.01
        pair_range = auto_range if opts.separation_range is None else opts.separation_range
        if sep and pair_range < distance:
            raise ValueError(
                f"separation_range={pair_range} is below the required distance {distance} "
                "(safe_distance + separation_margin): pairs that must be kept apart would get "
                "no row"
            )
        return cls(
            v_max=v_max,
            a_max=a_max,
            dynamics=dyn,
            separation=sep,
            world=world,
            accel=accel,
            axis_speed=axis_speed,
            speed_rows=dyn and square < implied,
            axis_accel=accel + world.damping_rate * axis_speed,
            distance=distance,
            pair_range=pair_range,
        )
