"""Back-end of the hybrid planner (Section III): minimal snap with safety-zone corridors.

``qp.smooth(waypoints, dt, method=...)`` turns front-end waypoints ``[..., n_waypoints, 2]`` into
piecewise-polynomial ``Trajectory`` objects (jit/vmap/grad-compatible pytrees). Methods:
``polyline``, ``cubic_spline``, ``min_snap`` (closed form) and ``min_snap_corridor`` (the paper's
QP, with the world's dynamics and the robots' separation by default; solved by a batched interior
point whose Newton system is banded in the B-spline basis and solved in float64, ``qp.banded``, by
a batched shared-factorization ADMM or by jaxopt's BoxOSQP). ``qp.metrics`` holds the Table V
metrics and the continuous-time separation check.

Equation numbers follow the numbering used throughout this project: (16)-(18) the snap cost and
the equality constraints, (19) the safety-zone boxes, (20)-(21) the comfort and smoothness metrics.
"""

from qp.api import smooth
from qp.metrics import (
    action_profile,
    cost_comfort,
    cost_energy,
    cost_smooth,
    min_pairwise_distance,
    path_length,
    step_actions,
    trajectory_metrics,
)
from qp.options import METHODS, SOLVERS, SmoothOptions, SolverOptions, split_overrides
from qp.trajectory import Reason, SolveStatus, Trajectory
from qp.world import WorldModel

__all__ = [
    "METHODS",
    "SOLVERS",
    "Reason",
    "SmoothOptions",
    "SolveStatus",
    "SolverOptions",
    "Trajectory",
    "WorldModel",
    "action_profile",
    "cost_comfort",
    "cost_energy",
    "cost_smooth",
    "min_pairwise_distance",
    "path_length",
    "smooth",
    "split_overrides",
    "step_actions",
    "trajectory_metrics",
]
