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
from qp.options import METHODS, SmoothOptions
from qp.spline import cubic_spline_coeffs, polyline_coeffs
from qp.structure import make_layout
from qp.trajectory import SolveStatus, Trajectory

__all__ = ["smooth"]


@dataclasses.dataclass(frozen=True)
class _Spec:
    """Everything static about one call: the jit cache key."""

    method: str
    step_durations: tuple[float, ...]
    opts: SmoothOptions


def _concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _validate(
    waypoints: Any, dt: Any, method: str, boundary: dict[str, Any], opts: SmoothOptions
) -> tuple[jax.Array, tuple[float, ...], dict[str, jax.Array]]:
    """Checks every argument before tracing; raises ``ValueError`` naming the bad one."""
    if method not in METHODS:
        raise ValueError(f"method must be one of {METHODS}, got {method!r}")
    opts.validate()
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
    start_vel: jax.Array | None = None,
    start_acc: jax.Array | None = None,
    end_vel: jax.Array | None = None,
    end_acc: jax.Array | None = None,
    options: SmoothOptions | None = None,
    **option_overrides: Any,
) -> Trajectory:
    """Turns front-end waypoints into piecewise-polynomial trajectories.

    Args:
      waypoints: ``[..., n_waypoints, 2]`` positions, one every ``dt`` seconds; any leading dims
        (robots, scenes) are batched. Differentiable (``jax.grad``) for every method.
      dt: seconds between consecutive waypoints: a scalar or ``[n_waypoints - 1]`` durations.
        Static (concrete): the time allocation fixes the problem structure.
      method: ``"polyline"`` (Table V's "Original Wpts"), ``"cubic_spline"``, ``"min_snap"``
        (waypoints pinned, Eq. (16)-(18)) or ``"min_snap_corridor"`` (the paper's safety-zone QP,
        Eq. (16)-(19)).
      start_vel, start_acc, end_vel, end_acc: boundary states ``[..., 2]`` (default zero: start and
        stop at rest, as in Section IV-C).
      options: a ``SmoothOptions``; keyword overrides (``half_length=0.05``, ``solver="boxosqp"``,
        ...) are applied on top.

    Returns:
      A ``Trajectory`` with ``coeffs [..., K, n+1, 2]``, ``durations [..., K]`` and ``status``.
      ``min_snap_corridor`` falls back to ``min_snap`` (``status.fallback``) where the QP did not
      converge, e.g. when the bounds make it infeasible (``status.infeasible``).

    Raises:
      ValueError: naming the argument, for fewer than two waypoints, non-finite waypoints or
        boundary states, non-positive or non-finite ``dt``, a bad option (order outside 5..7,
        non-positive corridor size, ...) or an unknown method. Raised before tracing.
    """
    opts = options if options is not None else SmoothOptions()
    if not isinstance(opts, SmoothOptions):
        raise ValueError(f"options must be a SmoothOptions, got {type(opts).__name__}")
    fields = {f.name for f in dataclasses.fields(SmoothOptions)}
    for k in option_overrides:
        if k not in fields:
            raise ValueError(f"unknown option {k!r}; valid: {sorted(fields)}")
    opts = dataclasses.replace(opts, **option_overrides)
    boundary = {
        "start_vel": start_vel,
        "start_acc": start_acc,
        "end_vel": end_vel,
        "end_acc": end_acc,
    }
    w, steps, bc = _validate(waypoints, dt, method, boundary, opts)
    return _smooth_core(_Spec(method, steps, opts), w, bc)


@functools.partial(jax.jit, static_argnums=0)
def _smooth_core(spec: _Spec, waypoints: jax.Array, bc: dict[str, jax.Array]) -> Trajectory:
    """The traced part of ``smooth``; one compilation per (spec, shapes, dtype)."""
    opts = spec.opts
    lay = make_layout(spec.step_durations, opts.stride)
    lead = waypoints.shape[:-2]
    p = waypoints.shape[-2]
    dtype = waypoints.dtype
    w = waypoints.reshape((-1, p, 2))  # [B, P, 2]
    b = w.shape[0]
    extra = jnp.stack(
        [bc["start_vel"], bc["start_acc"], bc["end_vel"], bc["end_acc"]], axis=-2
    ).reshape((b, 4, 2))
    data = jnp.concatenate([w, extra], axis=1)  # [B, P+4, 2]
    kept = w[:, jnp.asarray(lay.kept, jnp.int32)]  # [B, K+1, 2]
    cst = _corridor.Static(spec.step_durations, opts)

    def min_snap() -> jax.Array:
        lmap = minsnap_map(spec.step_durations, opts.order, opts.continuity, opts.stride)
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
        coeffs_qp, cs = _corridor.solve_corridor(cst, data)
        ms = min_snap()
        accept = cs.converged & jnp.isfinite(coeffs_qp).all(axis=(-1, -2, -3))
        coeffs = jnp.where(accept[:, None, None, None], coeffs_qp, ms)
        viol = _corridor.violation(cst, jax.lax.stop_gradient(coeffs), data)
        status = SolveStatus(
            converged=cs.converged,
            iterations=cs.iterations,
            primal_residual=cs.primal_residual,
            dual_residual=cs.dual_residual,
            gap=cs.gap,
            max_violation=viol,
            infeasible=cs.infeasible,
            fallback=~accept,
        )
    if spec.method != "min_snap_corridor":
        viol = _corridor.violation(cst, jax.lax.stop_gradient(coeffs), data)
        status = SolveStatus.trivial((b,), viol)
    coeffs = coeffs.astype(dtype)
    durations = jnp.broadcast_to(jnp.asarray(lay.durations, dtype), (b, lay.num_segments))
    status = jax.tree.map(lambda a: a.reshape(lead + a.shape[1:]), status)
    return Trajectory(
        coeffs=coeffs.reshape(lead + coeffs.shape[1:]),
        durations=durations.reshape(lead + (lay.num_segments,)),
        status=status,
        method=spec.method,
    )
