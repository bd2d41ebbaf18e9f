"""The linear rows of the corridor QP on one axis's coefficients, in numpy float64.

Every row bounds a linear function of the normalized-time coefficients ``x`` ``[C]`` of one axis
(``qp.poly``) around a centre that is linear in the waypoint data ``d`` ``[D]`` (``qp.structure``):

    | E x - M d | <= half[axis]          (row ``E`` [C], centre map ``M`` [D])

Kinds (``RowKind``):

* ``BOX`` (Eq. (19)): the position at every sample time inside the safety zone around the
  front-end polyline.
* ``VEL``, ``ACC``: the paper's per-axis speed and acceleration bounds at the samples.
* ``ACTION``: ``acc + (damping/dt) vel``, the action the world needs (its continuous-time
  dynamics ``dv/dt = a - (damping/dt) v``), at the Bernstein control points of every segment: a
  polynomial lies in the convex hull of its control points, so the bound holds for every t.
* ``SPEED``: the velocity at the Bernstein control points of every segment (for all t).
* ``STEP_ACTION``: the action of the world's discrete step that moves a robot from the plan's
  position at step k to its position at step k + 1 (exact: ``v_k = (p_k - p_{k-1}) / dt`` and
  ``a_k = (v_{k+1} - (1 - damping) v_k) / dt``, with ``v_0`` the start velocity).
* ``STEP_SPEED``: the velocity of the discrete step, ``(p_{k+1} - p_k) / dt``.
"""

from __future__ import annotations

import dataclasses
import enum
import math

import numpy as np

from qp.options import Limits
from qp.poly import basis, bernstein
from qp.structure import Layout

__all__ = ["RowKind", "RowSet", "build_rows", "sample_times"]


class RowKind(enum.IntEnum):
    BOX = 0
    VEL = 1
    ACC = 2
    ACTION = 3
    SPEED = 4
    STEP_ACTION = 5
    STEP_SPEED = 6


@dataclasses.dataclass(frozen=True, eq=False)
class RowSet:
    """``R`` rows on one axis: ``|eval x - center d| <= half[axis]``."""

    eval: np.ndarray  # [R, C] row on the coefficients of one axis
    center: np.ndarray  # [R, D] centre, linear in the data
    half: np.ndarray  # [2, R] half-widths per axis (physical units)
    unit: np.ndarray  # [R] physical size of one row unit (the bound of the row's kind)
    kind: np.ndarray  # [R] RowKind
    time: np.ndarray  # [R] seconds (the segment start for Bernstein rows)


def sample_times(lay: Layout, r: float) -> np.ndarray:
    """Every multiple of ``r`` from 0 to the end (the end itself appended if not a multiple)."""
    total = float(lay.step_times[-1])
    j = int(np.floor(total / r + 1e-9))
    t = np.arange(j + 1) * r
    if total - t[-1] > 1e-9 * max(1.0, total):
        t = np.append(t, total)
    return t


def _eval(lay: Layout, order: int, t: np.ndarray, d: int) -> np.ndarray:
    """``[len(t), C]``: rows giving the ``d``-th time derivative at absolute times ``t``."""
    n1 = order + 1
    seg, s = lay.locate(np.asarray(t, np.float64))
    out = np.zeros((len(seg), lay.num_segments * n1))
    bas = basis(order, s, d) / lay.durations[seg, None] ** d
    for j, k in enumerate(seg):
        out[j, k * n1 : (k + 1) * n1] = bas[j]
    return out


def _derivative(order: int, d: int) -> np.ndarray:
    """``[order+1, order+1]``: monomial coefficients of ``f`` -> those of ``d^d f / ds^d``."""
    m = np.zeros((order + 1, order + 1))
    for i in range(order + 1 - d):
        m[i, i + d] = math.perm(i + d, d)
    return m


def _control_rows(lay: Layout, order: int, vel: float, acc: float) -> np.ndarray:
    """Bernstein control points of ``vel * v(t) + acc * a(t)`` on every segment: ``[R, C]``.

    Degree ``order - 1`` per segment. The last control point of a segment equals the first of the
    next (the expression is continuous at the joints for continuity >= 2), so each segment keeps
    its first ``order - 1`` points and the last segment also its end point: ``K (n-1) + 1`` rows.
    """
    n1 = order + 1
    deg = order - 1
    conv = bernstein(deg)
    rows = []
    for k, t in enumerate(lay.durations):
        expr = vel * _derivative(order, 1) / t + acc * _derivative(order, 2) / t**2  # [n+1, n+1]
        ctrl = conv @ expr[: deg + 1]  # [deg+1, n+1]
        keep = deg + 1 if k == lay.num_segments - 1 else deg
        for b in ctrl[:keep]:
            r = np.zeros(lay.num_segments * n1)
            r[k * n1 : (k + 1) * n1] = b
            rows.append(r)
    return np.stack(rows)


def build_rows(lay: Layout, order: int, r: float, half: tuple[float, float], lim: Limits) -> RowSet:
    """Every row of the problem (Eq. (19), the paper's v/a bounds and the world rows).

    ``half``: the box half-sizes ``(l, w)``; ``lim``: the resolved bounds (``qp.options.Limits``).
    """
    p = lay.num_points
    dsize = lay.data_size
    times = sample_times(lay, r)
    parts = []

    def add(kind, ev, center, half_xy, unit, t):
        nr = ev.shape[0]
        h = np.broadcast_to(np.asarray(half_xy, np.float64).reshape(-1, 1), (2, nr))
        parts.append((ev, center, h, np.full(nr, unit), np.full(nr, int(kind)), t))

    eye = np.eye(p)
    interp = np.stack([np.interp(times, lay.step_times, eye[i]) for i in range(p)], 1)  # [J, P]
    box_center = np.zeros((times.size, dsize))
    box_center[:, :p] = interp
    add(
        RowKind.BOX, _eval(lay, order, times, 0), box_center, [[half[0]], [half[1]]], half[0], times
    )
    zero = np.zeros((times.size, dsize))
    if math.isfinite(lim.v_max):
        add(RowKind.VEL, _eval(lay, order, times, 1), zero, lim.v_max, lim.v_max, times)
    if math.isfinite(lim.a_max):
        add(RowKind.ACC, _eval(lay, order, times, 2), zero, lim.a_max, lim.a_max, times)
    if lim.dynamics:
        w = lim.world
        c = w.damping_rate
        seg_t = np.concatenate([np.repeat(lay.step_times[lay.kept][:-1], order - 1), [times[-1]]])
        act = _control_rows(lay, order, c, 1.0)
        add(RowKind.ACTION, act, np.zeros((act.shape[0], dsize)), lim.accel, lim.accel, seg_t)
        if lim.speed_rows:
            spd = _control_rows(lay, order, 1.0, 0.0)
            add(RowKind.SPEED, spd, np.zeros((spd.shape[0], dsize)), lim.axis_speed,
                lim.axis_speed, seg_t)  # fmt: skip
        steps = int(np.floor(float(lay.step_times[-1]) / w.dt + 1e-9))
        tk = np.arange(steps + 1) * w.dt
        pos = _eval(lay, order, tk, 0)  # [S+1, C]
        vel = (pos[1:] - pos[:-1]) / w.dt  # [S, C] v_{k+1}
        prev = np.concatenate([np.zeros((1, pos.shape[1])), vel[:-1]])  # v_k (v_0 from data)
        step_act = (vel - (1.0 - w.damping) * prev) / w.dt
        center = np.zeros((steps, dsize))
        center[0, p] = (1.0 - w.damping) / w.dt  # a_0 = (v_1 - (1 - c) v_0) / dt, v_0 = start
        add(RowKind.STEP_ACTION, step_act, center, lim.accel, lim.accel, tk[:-1])
        if lim.speed_rows:
            add(RowKind.STEP_SPEED, vel, np.zeros((steps, dsize)), lim.axis_speed,
                lim.axis_speed, tk[1:])  # fmt: skip
    ev, center, h, unit, kind, t = (np.concatenate(a, axis=-1 if i == 2 else 0)
                                    for i, a in enumerate(zip(*parts, strict=True)))  # fmt: skip
    return RowSet(eval=ev, center=center, half=h, unit=unit, kind=kind, time=t)
