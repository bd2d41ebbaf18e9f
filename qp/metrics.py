"""Trajectory quality metrics of Table V (Eq. (20)-(21) and the text below them), and separation.

Fixed discretization (the paper does not give one; our choice): every method is sampled at the
same times, every ``interval = r = 0.05`` s from 0 to the end (the end included), so the four
back-ends of Table V are compared on equal terms. (The paper's Table V appears to measure the raw
waypoints on their own, coarser points: its ``cost_smooth``, a sum over points, is -29 for them
and about -108 for the smooth trajectories.)

On points ``P_0 .. P_{n-1}`` (``[..., n, 2]``) ``h`` seconds apart:

* ``cost_comfort`` (Eq. (20)): ``sum_i |P_{i-1} + P_{i+1} - 2 P_i|^2`` over interior points (m^2).
* ``cost_smooth`` (Eq. (21)): ``-sum_i cos(angle between P_i - P_{i-1} and P_{i+1} - P_i)``;
  a term whose steps are shorter than ``min_step`` (a robot at rest) is skipped (our choice: the
  cosine is undefined there).
* ``cost_energy``: ``sum_i |a_{i+1} - a_i|^2`` with ``a_i = (P_{i+1} - 2 P_i + P_{i-1}) / h^2``
  the finite-difference acceleration (m^2/s^4); the same formula for every method, so the
  polyline's corners count as the acceleration spikes a robot tracking it would need.
* ``path_length``: ``sum_i |P_{i+1} - P_i|`` (m).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from qp.trajectory import Trajectory
from qp.world import WorldModel

__all__ = [
    "DEFAULT_INTERVAL",
    "action_profile",
    "cost_comfort",
    "cost_energy",
    "cost_smooth",
    "min_pairwise_distance",
    "path_length",
    "sample",
    "sample_times",
    "step_actions",
    "trajectory_metrics",
]

DEFAULT_INTERVAL = 0.05
"""Metric sampling interval in seconds (Table IV's r)."""


def sample_times(total: float, interval: float) -> np.ndarray:
    """``0, h, 2h, ...`` up to ``total``; ``total`` appended if not a multiple (to 1e-6)."""
    if not (math.isfinite(interval) and interval > 0):
        raise ValueError(f"interval must be a finite number > 0, got {interval!r}")
    slack = 1e-6 * max(1.0, total)  # durations may come from float32 arrays
    j = int(np.floor((total + slack) / interval))
    t = np.arange(j + 1) * interval
    if total - t[-1] > slack:
        t = np.append(t, total)
    return t


def sample(traj: Trajectory, interval: float = DEFAULT_INTERVAL) -> jax.Array:
    """Positions at ``sample_times(total, interval)``: ``[..., M, 2]``.

    Needs concrete durations (call outside ``jit``, or evaluate at your own times); a batch is
    sampled to its longest duration (shorter trajectories hold their end point).
    """
    if isinstance(traj.durations, jax.core.Tracer):
        raise ValueError("sample needs concrete durations; call it outside jit")
    total = float(np.max(np.sum(np.asarray(traj.durations, np.float64), axis=-1)))
    return traj.evaluate(jnp.asarray(sample_times(total, interval), traj.coeffs.dtype))


def cost_comfort(points: jax.Array) -> jax.Array:
    """Eq. (20) on ``[..., n, 2]`` -> ``[...]``."""
    d2 = points[..., :-2, :] + points[..., 2:, :] - 2.0 * points[..., 1:-1, :]
    return jnp.sum(d2**2, axis=(-1, -2))


def cost_smooth(points: jax.Array, min_step: float = 1e-9) -> jax.Array:
    """Eq. (21) on ``[..., n, 2]`` -> ``[...]`` (-1 per straight interior point)."""
    a = points[..., 1:-1, :] - points[..., :-2, :]
    b = points[..., 2:, :] - points[..., 1:-1, :]
    na = jnp.linalg.norm(a, axis=-1)
    nb = jnp.linalg.norm(b, axis=-1)
    ok = (na > min_step) & (nb > min_step)
    cos = jnp.sum(a * b, axis=-1) / jnp.where(ok, na * nb, 1.0)
    return -jnp.sum(jnp.where(ok, cos, 0.0), axis=-1)


def cost_energy(points: jax.Array, interval: float = DEFAULT_INTERVAL) -> jax.Array:
    """Sum of squared changes of finite-difference accelerations, ``[..., n, 2]`` -> ``[...]``."""
    acc = (points[..., 2:, :] - 2.0 * points[..., 1:-1, :] + points[..., :-2, :]) / interval**2
    return jnp.sum((acc[..., 1:, :] - acc[..., :-1, :]) ** 2, axis=(-1, -2))


def path_length(points: jax.Array) -> jax.Array:
    """Length of the polyline through ``[..., n, 2]`` -> ``[...]``."""
    return jnp.sum(jnp.linalg.norm(points[..., 1:, :] - points[..., :-1, :], axis=-1), axis=-1)


def trajectory_metrics(
    traj: Trajectory, interval: float = DEFAULT_INTERVAL
) -> dict[str, jax.Array]:
    """The four Table V metrics of every trajectory (``[...]`` each), sampled every ``interval``."""
    pts = sample(traj, interval)
    return {
        "cost_comfort": cost_comfort(pts),
        "cost_smooth": cost_smooth(pts),
        "cost_energy": cost_energy(pts, interval),
        "path_length": path_length(pts),
    }


def min_pairwise_distance(team: Trajectory | jax.Array, interval: float = 0.01) -> jax.Array:
    """Smallest distance between any two robots at any time: ``[...]`` (``inf`` for one robot).

    ``team`` is a ``Trajectory`` batched ``[..., n_robots]`` (densely sampled every ``interval``
    seconds, default 0.01 s, a fifth of r), or sampled positions ``[..., n_robots, M, 2]`` (e.g.
    the raw waypoints, to compare the separation before and after smoothing).
    """
    pts = sample(team, interval) if isinstance(team, Trajectory) else jnp.asarray(team)
    n = pts.shape[-3]
    if n < 2:
        return jnp.full(pts.shape[:-3], jnp.inf, pts.dtype)
    i, j = np.triu_indices(n, k=1)
    diff = pts[..., i, :, :] - pts[..., j, :, :]  # [..., pairs, M, 2]
    return jnp.sqrt(jnp.min(jnp.sum(diff**2, axis=-1), axis=(-1, -2)))


def action_profile(
    traj: Trajectory, world: Any, interval: float = 0.01
) -> tuple[jax.Array, jax.Array]:
    """What a robot of ``world`` (an ``envs.EnvParams`` or ``qp.WorldModel``) needs to follow
    ``traj``, sampled every ``interval`` s: the peak per-axis action
    ``|acc + (damping/dt) vel| / max_accel`` (the world's continuous-time dynamics; above 1 the
    plan cannot be driven) and the peak speed ``|vel|`` (m/s), each ``[...]``.
    """
    w = WorldModel.from_env(world)
    total = float(np.max(np.sum(np.asarray(traj.durations, np.float64), axis=-1)))
    t = jnp.asarray(sample_times(total, interval), traj.coeffs.dtype)
    vel, acc = traj.evaluate(t, 1), traj.evaluate(t, 2)
    act = jnp.abs(acc + w.damping_rate * vel) / w.max_accel
    return jnp.max(act, axis=(-1, -2)), jnp.max(jnp.linalg.norm(vel, axis=-1), axis=-1)


def step_actions(traj: Trajectory, world: Any, start_vel: jax.Array | None = None) -> jax.Array:
    """The world's actions (in ``[-1, 1]`` where drivable) that reproduce ``traj`` at every step:
    with ``p_k`` the plan at ``k dt``, ``v_k = (p_k - p_{k-1}) / dt`` (``v_0 = start_vel``, default
    0) and ``a_k = (v_{k+1} - (1 - damping) v_k) / (dt max_accel)``, ``[..., S, 2]`` for the ``S``
    whole steps of the plan. Feeding them to ``envs.MultiRobotEnv.step_env`` from the plan's start
    at ``start_vel`` moves the robots through ``p_1, ..., p_S`` (to rounding), as long as every
    action is within [-1, 1] and no step exceeds ``max_speed`` or leaves the arena.
    """
    w = WorldModel.from_env(world)
    total = float(np.max(np.sum(np.asarray(traj.durations, np.float64), axis=-1)))
    steps = int(np.floor(total / w.dt + 1e-9))
    p = traj.evaluate(jnp.arange(steps + 1, dtype=traj.coeffs.dtype) * w.dt)  # [..., S+1, 2]
    v = (p[..., 1:, :] - p[..., :-1, :]) / w.dt  # [..., S, 2] v_1 .. v_S
    v0 = (
        jnp.zeros_like(v[..., :1, :]) if start_vel is None else jnp.asarray(start_vel)[..., None, :]
    )
    prev = jnp.concatenate([jnp.broadcast_to(v0, v[..., :1, :].shape), v[..., :-1, :]], axis=-2)
    return (v - (1.0 - w.damping) * prev) / (w.dt * w.max_accel)
