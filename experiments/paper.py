"""The paper's published numbers and the names of its methods and back-ends.

He, Dong, Song and Sun, *Multi-agent Soft Actor-Critic Based Hybrid Motion Planner for Mobile
Robots*, TNNLS 2022, Section IV. Its numbers come from its own world and reward; the reports list
them for reference, not for comparison number by number.
"""

from __future__ import annotations

__all__ = [
    "BACKEND_LABELS",
    "METHOD_NAMES",
    "LEARNED_BASELINES",
    "PAPER_FIG6_MIN_DISTANCE",
    "PAPER_TABLE_III",
    "PAPER_TABLE_III_COLUMNS",
    "PAPER_TABLE_V",
    "PAPER_TABLE_V_COLUMNS",
]

METHOD_NAMES = {
    "masac": "MASAC",
    "masac_filtered": "MASAC + filter",
    "orca": "ORCA",
    "orca_tuned": "ORCA tuned",
    "scripted": "Scripted",
    "maddpg": "MADDPG",
    "matd3": "MATD3",
    "maac": "MAAC",
}
"""Short name of every method of the evaluation (bar-chart labels, the paper's rows)."""

LEARNED_BASELINES = ("maddpg", "matd3", "maac")
"""The paper's learned baselines: a row is a shipped policy or a run's validated seed, empty
without either."""

PAPER_TABLE_III_COLUMNS = (
    "Avg total distance",
    "Avg total time",
    "Avg total reward",
    "Collision numbers",
    "Success rate",
)
PAPER_TABLE_III = {
    "orca": ("1.928", "114.538", "-", "10(9049)", "73.627%"),
    "matd3": ("3.497", "124.013", "-28.804", "25(9673)", "92.301%"),
    "maac": ("3.209", "123.679", "-33.695", "14(9647)", "92.051%"),
    "masac": ("2.969", "118.897", "-39.545", "2(9274)", "93.592%"),
}
"""Table III of the paper, as printed (MADDPG has no row there)."""

PAPER_FIG6_MIN_DISTANCE = {"orca": 0.301, "masac": 0.311, "matd3": 0.269, "maac": 0.564}
"""Fig. 6 of the paper: minimum pairwise distance (m) in its 3-robot crossing scene."""

BACKEND_LABELS = {
    "polyline": "Original waypoints (polyline)",
    "cubic_spline": "Cubic spline",
    "min_snap": "Minimal snap",
    "min_snap_corridor": "Ours (minimal snap + safety zone)",
}
"""Row labels of Table V for each ``qp.METHODS`` entry."""

PAPER_TABLE_V_COLUMNS = ("cost_comfort", "cost_smooth", "cost_energy", "L_distance")
PAPER_TABLE_V = {
    "polyline": (1.053e-2, -28.955, 5.489, 2.081),
    "cubic_spline": (1.886e-5, -51.558, 14.298, 2.945),
    "min_snap": (1.501e-5, -109.914, 0.278, 2.945),
    "min_snap_corridor": (1.201e-6, -107.171, 0.018, 2.824),
}
"""Table V of the paper (its discretization is not given)."""
