"""The physical reference of Table III: every robot alone on its straight line at full
acceleration, in the world's exact dynamics, and the dominant-axis bound no controller beats."""

from __future__ import annotations

from typing import Any

import numpy as np

__all__ = ["reference_summary", "straight_line_reference"]


def _full_accel_steps(length: np.ndarray, accel: np.ndarray, params, radius: float) -> np.ndarray:
    """Steps of a 1-D drive at constant acceleration ``accel`` (m/s^2) from rest until the
    remaining distance ``length - s`` is below ``radius``, with the world's damping and speed cap
    (``w' = min((1 - damping) w + accel dt, max_speed)``, ``s' = s + w' dt``); at least 1."""
    dt, damp, vmax = float(params.dt), float(params.damping), float(params.max_speed)
    w = np.zeros_like(length)
    s = np.zeros_like(length)
    steps = np.zeros(length.shape, np.int64)
    k = 0
    while (steps == 0).any():
        k += 1
        if k > 100_000:  # unreachable for any valid world; guards an infinite loop
            raise RuntimeError("straight-line reference did not converge")
        w = np.minimum((1.0 - damp) * w + accel * dt, vmax)
        s = s + w * dt
        steps = np.where((steps == 0) & (np.abs(length - s) < radius), k, steps)
    return steps


def straight_line_reference(starts: Any, goals: Any, params) -> dict[str, np.ndarray]:
    """The physical reference of Table III, per scene (``starts``/``goals`` ``[E, N, 2]``).

    ``steps`` ``[E, N]``: every robot drives its straight line from rest at full acceleration,
    ignoring the others, exactly in the world's dynamics: the action is the direction scaled so
    that its larger component is 1 (the per-axis clip), i.e. acceleration ``max_accel /
    max(|u_x|, |u_y|)`` along the line, with the damping and the speed cap; the count is the first
    step within ``goal_radius`` (the metric's convention). ``axis_bound`` ``[E, N]`` is a bound no
    controller can beat: the dominant axis alone must cover ``max(|dx|, |dy|) - goal_radius`` with
    at most ``max_accel`` along it. ``distance`` ``[E, N]``: ``max(|goal - start| - goal_radius,
    0)``, the shortest path into the goal disc.
    """
    s = np.asarray(starts, np.float64)
    g = np.asarray(goals, np.float64)
    d = g - s
    length = np.linalg.norm(d, axis=-1)
    u = d / np.where(length > 0, length, 1.0)[..., None]
    dominant = np.abs(u).max(axis=-1)
    accel = float(params.max_accel) / np.where(dominant > 0, dominant, 1.0)
    radius = float(params.goal_radius)
    steps = _full_accel_steps(length, accel, params, radius)
    axis_len = np.abs(d).max(axis=-1)
    axis = _full_accel_steps(
        axis_len, np.full_like(axis_len, float(params.max_accel)), params, radius
    )
    return {
        "steps": steps,
        "axis_bound": np.minimum(axis, steps),
        "distance": np.maximum(length - radius, 0.0),
    }


def reference_summary(starts: Any, goals: Any, params) -> dict[str, float]:
    """Scene means of :func:`straight_line_reference` in Table III's units: ``total_time`` (steps
    summed over the robots, capped at the episode length like the metric), its uncapped value, the
    dominant-axis bound, ``total_distance`` and the share of scenes where every robot can arrive
    within the episode (``feasible``)."""
    ref = straight_line_reference(starts, goals, params)
    t_len = int(params.episode_length)
    return {
        "total_time": float(np.minimum(ref["steps"], t_len).sum(-1).mean()),
        "total_time_uncapped": float(ref["steps"].sum(-1).mean()),
        "axis_bound_time": float(np.minimum(ref["axis_bound"], t_len).sum(-1).mean()),
        "total_distance": float(ref["distance"].sum(-1).mean()),
        "feasible": float((ref["steps"] <= t_len).all(-1).mean()),
    }
