"""``qp.smooth``: front-end waypoints in, smooth trajectories out (Section III of the paper)."""

from __future__ import annotations

import dataclasses
import functools
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qp import corridor as _corridor
from qp.minsnap import minsnap_coeffs, minsnap_map
from qp.options import METHODS, SmoothOptions, SolverOptions, split_overrides
from qp.separation import certify
from qp.spline import cubic_spline_coeffs, polyline_coeffs
from qp.structure import make_layout
from qp.trajectory import Reason, SolveStatus, Trajectory
from qp.world import WorldModel

__all__ = ["smooth"]


@dataclasses.dataclass(frozen=True)
class _Spec:
    """Everything static about one call: the jit cache key."""

    method: str
    corridor: _corridor.Static


def _concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _validate(
    waypoints: Any, dt: Any, method: str, boundary: dict[str, Any]
) -> tuple[jax.Array, tuple[float, ...], dict[str, jax.Array]]:
    """Checks every argument before tracing; raises ``ValueError`` naming the bad one."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    w = jnp.asarray(waypoints)
    if not jnp.issubdtype(w.dtype, jnp.floating):
        w = w.astype(jnp.float32)
    if w.ndim < 2 or w.shape[-1] != 2:
        raise ValueError(f"waypoints must have shape [..., n_waypoints, 2], got {list(w.shape)}")
    p = w.shape[-2]
    if p < 2:
        raise ValueError(f"waypoints needs at least two waypoints along axis -2, got {p}")
    if _concrete(waypoints) and not np.all(np.isfinite(np.asarray(waypoints, np.float64))):
        raise ValueError("waypoints must be finite (found NaN or inf)")
    if not _concrete(dt):
        raise ValueError("dt must be concrete (a Python float or a numpy array), not traced")
    d = np.asarray(dt, np.float64)
    if d.ndim == 0:
        d = np.full(p - 1, float(d))
    if d.shape != (p - 1,):
        raise ValueError(f"dt must be a scalar or have shape [n_waypoints - 1 = {p - 1}]")
    if not np.all(np.isfinite(d)):
        raise ValueError(f"dt must be finite, got {dt!r}")
    if not np.all(d > 0):
        raise ValueError(f"dt must be > 0 (segment durations), got {dt!r}")
    bc = {}
    for name, value in boundary.items():
        if value is None:
            bc[name] = jnp.zeros(w.shape[:-2] + (2,), w.dtype)
            continue
        v = jnp.asarray(value, w.dtype)
        try:
            v = jnp.broadcast_to(v, w.shape[:-2] + (2,))
        except ValueError:
            raise ValueError(
                f"{name} must broadcast to {list(w.shape[:-2]) + [2]}, got {list(v.shape)}"
            ) from None
        if _concrete(value) and not np.all(np.isfinite(np.asarray(value, np.float64))):
            raise ValueError(f"{name} must be finite")
        bc[name] = v
    return w, tuple(float(x) for x in d), bc


def smooth(
    waypoints: jax.Array,
    dt: float | np.ndarray,
    method: str = "min_snap_corridor",
    *,
    world: Any = None,
    start_vel: jax.Array | None = None,
    start_acc: jax.Array | None = None,
    end_vel: jax.Array | None = None,
    end_acc: jax.Array | None = None,
    options: SmoothOptions | None = None,
    solver_options: SolverOptions | None = None,
    **option_overrides: Any,
) -> Trajectory:
    """Turns front-end waypoints into piecewise-polynomial trajectories.

    Args:
      waypoints: ``[..., n_waypoints, 2]`` positions, one every ``dt`` seconds; any leading dims
        are batched. With ``world``, axis -3 is the team (``[..., n_robots, n_waypoints, 2]``):
        its robots are kept apart and their separation certified. Differentiable (``jax.grad``)
        for every method.
      dt: seconds between consecutive waypoints: a scalar or ``[n_waypoints - 1]`` durations.
        Static (concrete): the time allocation fixes the problem structure.
      method: ``"polyline"`` (Table V's "Original Wpts"), ``"cubic_spline"``, ``"min_snap"``
        (waypoints pinned, Eq. (16)-(18)) or ``"min_snap_corridor"`` (the safety-zone QP,
        Eq. (16)-(19), plus the world's rows with a world).
      world: an ``envs.EnvParams`` (concrete): the plan must be drivable there (its dynamics,
        speed cap and arena) and keep the team ``safe_distance`` apart. ``None``: the paper's QP.
      start_vel, start_acc, end_vel, end_acc: boundary states ``[..., 2]`` (default zero: start and
        stop at rest, as in Section IV-C).
      options: a ``SmoothOptions`` (the problem); solver_options: a ``SolverOptions``; keyword
        overrides of either (``half_length=0.05``, ``solver="boxosqp"``, ...) go on top.

    Returns:
      A ``Trajectory`` with ``coeffs [..., K, n+1, 2]``, ``durations [..., K]`` and ``status``
      (``qp.SolveStatus``: ``converged``, ``feasible``, ``safe``, ``fallback`` and ``reason``, per
      trajectory; ``status.per_scene()`` per team). Where the QP is not solved the solver's best
      feasible point (else its least-violating one) is returned, flagged; never NaN.

    Raises:
      ValueError: naming the argument, for fewer than two waypoints, non-finite waypoints or
        boundary states, non-positive or non-finite ``dt``, a bad or unknown option (order outside
        5..7, non-positive corridor size, continuity 2, ...), an option that contradicts the
        world (``speed_limit`` above its ``max_speed``, a negative ``separation_margin``, ...) or
        an unknown method. Raised before tracing.
      TypeError: for ``world``, ``options`` or ``solver_options`` of the wrong type.
    """
    opts, sopts = split_overrides(options, solver_options, **option_overrides)
    wm = None if world is None else WorldModel.from_env(world)
    opts.validate(wm)
    boundary = {
        "start_vel": start_vel,
        "start_acc": start_acc,
        "end_vel": end_vel,
        "end_acc": end_acc,
    }
    w, steps, bc = _validate(waypoints, dt, method, boundary)
    team = int(w.shape[-3]) if wm is not None and w.ndim >= 3 else 1
    st = _corridor.Static(steps, opts, sopts, wm, team)
    return _smooth_core(_Spec(method, st), w, bc)


def _finite_or(coeffs: jax.Array, other: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``coeffs`` where all of a trajectory is finite, else ``other``; and that mask ``[B]``."""
    ok = jnp.all(jnp.isfinite(coeffs), axis=(-1, -2, -3))
    return jnp.where(ok[:, None, None, None], coeffs, other), ok


def _reason(cs: _corridor.CorridorStatus, tol: float, finite: jax.Array) -> jax.Array:
    """``Reason`` of each corridor trajectory (the first that applies, in this order)."""
    r = jnp.where(cs.infeasible, Reason.INFEASIBLE, Reason.MAX_ITER)
    r = jnp.where(cs.converged, Reason.CONVERGED, r)
    r = jnp.where(cs.fixed_violation > tol, Reason.FIXED_ROW, r)
    return jnp.where(finite, r, Reason.NOT_FINITE).astype(jnp.int8)


@functools.partial(jax.jit, static_argnums=0)
def _smooth_core(spec: _Spec, waypoints: jax.Array, bc: dict[str, jax.Array]) -> Trajectory:
    """The traced part of ``smooth``; one compilation per (spec, shapes, dtype)."""
    st = spec.corridor
    opts = st.opts
    lay = make_layout(st.step_durations, opts.stride)
    lead = waypoints.shape[:-2]
    p = waypoints.shape[-2]
    dtype = waypoints.dtype
    w = waypoints.reshape((-1, p, 2))  # [B, P, 2]
    b = w.shape[0]
    team_poly = w.reshape((-1, st.team, p, 2)) if st.team > 1 else None  # [S, N, P, 2]
    extra = jnp.stack(
        [bc["start_vel"], bc["start_acc"], bc["end_vel"], bc["end_acc"]], axis=-2
    ).reshape((b, 4, 2))
    data = jnp.concatenate([w, extra], axis=1)  # [B, P+4, 2]
    kept = w[:, jnp.asarray(lay.kept, jnp.int32)]  # [B, K+1, 2]
    tol = st.solver.tol

    def min_snap() -> jax.Array:
        lmap = minsnap_map(st.step_durations, opts.order, opts.continuity, opts.stride)
        off = w[:, :1, :]
        rel = jnp.concatenate([w - off, extra], axis=1)
        return minsnap_coeffs(lmap, rel).at[:, :, 0, :].add(off)

    if spec.method == "polyline":
        coeffs = polyline_coeffs(kept, opts.order)
    elif spec.method == "cubic_spline":
        coeffs = cubic_spline_coeffs(
            kept,
            lay.durations,
            opts.order,
            opts.spline_bc,
            start=(extra[:, 0], extra[:, 1]),
            end=(extra[:, 2], extra[:, 3]),
        )
    elif spec.method == "min_snap":
        coeffs = min_snap()
    else:
        coeffs, cs = _corridor.solve_corridor(st, data, team_poly)
        coeffs, finite = _finite_or(coeffs, min_snap())
    sg = jax.lax.stop_gradient
    viol = _corridor.violation(st, sg(coeffs), data, team_poly)
    lim = st.qp.limits
    feasible = viol <= tol
    if st.team > 1:
        cap = jnp.where(feasible, lim.axis_accel * (1.0 + tol), jnp.inf) if lim.dynamics else None
        cap = None if cap is None else cap.reshape(-1, st.team)
        sep, _ = certify(
            sg(coeffs).reshape((-1, st.team) + coeffs.shape[1:]), lay.durations,
            _corridor.CERT_INTERVAL, cap,
        )  # fmt: skip
        sep = sep.reshape(b)
    else:
        sep = jnp.full((b,), jnp.inf, dtype)
    safe_distance = lim.world.safe_distance if lim.world is not None else 0.0
    if spec.method != "min_snap_corridor":
        status = SolveStatus.closed_form(viol, tol, sep, safe_distance)
    else:
        reason = _reason(cs, tol, finite)
        status = SolveStatus(
            converged=cs.converged & finite,
            feasible=feasible,
            safe=sep >= safe_distance,
            fallback=~(cs.converged & finite),
            reason=reason,
            relaxed=cs.relaxed,
            crowded=cs.crowded,
            separation_active=cs.separation_active,
            iterations=cs.iterations,
            primal_residual=cs.primal_residual,
            dual_residual=cs.dual_residual,
            gap=cs.gap,
            max_violation=viol,
            infeasible=reason == Reason.INFEASIBLE,
            min_separation=sep,
        )
    coeffs = coeffs.astype(dtype)
    durations = jnp.broadcast_to(jnp.asarray(lay.durations, dtype), (b, lay.num_segments))
    status = jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), status)
    return Trajectory(
        coeffs=coeffs.reshape(lead + coeffs.shape[1:]),
        durations=durations.reshape(lead + (lay.num_segments,)),
        status=status,
        method=spec.method,
    )
