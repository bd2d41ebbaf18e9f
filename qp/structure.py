"""Time allocation, equality constraints (Eq. (16)-(18)) and their null space, in numpy float64.

Everything here depends only on the segment durations and the options, never on the waypoint
values: it is built once per problem structure (cached) and enters the jitted solve as constants.
The waypoint data of one axis is the vector ``d = [w_0, ..., w_{P-1}, v_0, a_0, v_T, a_T]``
(``P`` front-end waypoints, then the boundary velocity and acceleration), and every right-hand side
is a fixed linear map of ``d``.
"""

from __future__ import annotations

import dataclasses
import functools

import numpy as np

from qp.poly import basis, snap_gram

__all__ = ["Layout", "Reduction", "equality_constraints", "make_layout", "reduce", "snap_cost"]


@dataclasses.dataclass(frozen=True, eq=False)
class Layout:
    """Segments of a trajectory built from ``P`` waypoints ``step_durations[i]`` seconds apart."""

    step_times: np.ndarray  # [P] time stamp of every front-end waypoint, from 0
    kept: np.ndarray  # [K+1] indices of the waypoints that are segment joints
    durations: np.ndarray  # [K] segment durations T_k

    @property
    def num_points(self) -> int:
        return int(self.step_times.shape[0])

    @property
    def num_segments(self) -> int:
        return int(self.durations.shape[0])

    @property
    def data_size(self) -> int:
        """Length of the per-axis data vector ``d`` (waypoints then 4 boundary values)."""
        return self.num_points + 4

    def locate(self, t: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
        """Segment index and normalized time of absolute times ``t`` (a joint: later segment)."""
        knots = self.step_times[self.kept]  # [K+1]
        seg = np.clip(np.searchsorted(knots, t + 1e-12, side="right") - 1, 0, self.num_segments - 1)
        s = np.clip((t - knots[seg]) / self.durations[seg], 0.0, 1.0)
        return seg, s


@functools.lru_cache(maxsize=128)
def make_layout(step_durations: tuple[float, ...], stride: int) -> Layout:
    """Joints every ``stride`` waypoints (the last waypoint always kept)."""
    step_times = np.concatenate([[0.0], np.cumsum(np.asarray(step_durations, np.float64))])
    p = step_times.shape[0]
    kept = np.arange(0, p, stride)
    if kept[-1] != p - 1:
        kept = np.append(kept, p - 1)
    return Layout(step_times=step_times, kept=kept, durations=np.diff(step_times[kept]))


def snap_cost(lay: Layout, order: int) -> np.ndarray:
    """Block-diagonal Hessian of ``J = int (d^4 f/dt^4)^2 dt`` over all segments (Eq. (16)-(17)).

    ``[K(n+1), K(n+1)]``; segment ``k`` contributes ``T_k^-7 H`` in normalized time.
    """
    h = snap_gram(order)
    return np.kron(np.diag(lay.durations**-7.0), h)


def equality_constraints(
    lay: Layout, order: int, continuity: int, pinned: bool
) -> tuple[np.ndarray, np.ndarray]:
    """``A x = B d``: boundary states (Eq. (16)-(17)), continuity (Eq. (18)), pins.

    ``x`` stacks the normalized-time coefficients of the K segments of one axis, ``[K(n+1)]``.
    Rows: position, velocity and acceleration at start and end; derivatives ``0..continuity``
    equal across each joint; with ``pinned`` (classical minimal snap), the position at each
    interior joint equal to its waypoint. Derivative rows are multiplied by ``T^d`` (a row scaling
    that does not change the constraint). Returns ``A`` ``[m, K(n+1)]`` and ``B`` ``[m, P+4]``.
    """
    n1 = order + 1
    k_seg = lay.num_segments
    p = lay.num_points
    t = lay.durations
    rows_a, rows_b = [], []

    def row(blocks: dict[int, np.ndarray], data: dict[int, float]) -> None:
        a = np.zeros(k_seg * n1)
        for k, v in blocks.items():
            a[k * n1 : (k + 1) * n1] += v
        b = np.zeros(p + 4)
        for j, v in data.items():
            b[j] = v
        rows_a.append(a)
        rows_b.append(b)

    last = k_seg - 1
    for d in range(3):  # start and end: position, velocity, acceleration
        start_data = {0: 1.0} if d == 0 else {p + d - 1: t[0] ** d}
        row({0: basis(order, 0.0, d)[0]}, start_data)
        end_data = {p - 1: 1.0} if d == 0 else {p + d + 1: t[last] ** d}
        row({last: basis(order, 1.0, d)[0]}, end_data)
    for k in range(1, k_seg):  # joints
        for d in range(continuity + 1):
            scale = t[k] ** d
            row(
                {
                    k - 1: basis(order, 1.0, d)[0] * scale / t[k - 1] ** d,
                    k: -basis(order, 0.0, d)[0],
                },
                {},
            )
        if pinned:
            row({k: basis(order, 0.0, 0)[0]}, {int(lay.kept[k]): 1.0})
    return np.stack(rows_a), np.stack(rows_b)


@dataclasses.dataclass(frozen=True, eq=False)
class Reduction:
    """``x = X d + N z``: every ``x`` satisfying ``A x = B d``, with ``N`` orthonormal."""

    particular: np.ndarray  # [K(n+1), P+4] X = pinv(A) B
    null: np.ndarray  # [K(n+1), nz] N, orthonormal columns spanning ker(A)


def reduce(a: np.ndarray, b: np.ndarray) -> Reduction:
    """Eliminates the equality constraints with a fixed null-space basis (from the SVD of ``A``).

    Raises ``ValueError`` if the constraints are rank deficient (redundant or contradictory).
    """
    u, sv, vt = np.linalg.svd(a)
    m = a.shape[0]
    if sv[-1] <= 1e-10 * sv[0]:
        raise ValueError(
            f"equality constraints are rank deficient (singular value ratio {sv[-1] / sv[0]:.1e})"
        )
    pinv = vt[:m].T @ np.diag(1.0 / sv) @ u.T  # [N, m]
    return Reduction(particular=pinv @ b, null=vt[m:].T)
