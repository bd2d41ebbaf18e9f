"""Table V of the paper: the four back-ends on front-end waypoints (crossing scene, random scenes).

    python -m experiments.backend_table            # crossing + 20 random scenes
    python -m experiments.backend_table --scenes 5 # fewer random scenes

The front-end here is ``masac_jax.scripted.ScriptedPolicy`` (a goal seeker with repulsion) until a
learned one lands: ``rollout_waypoints`` produces ``[n_robots, T+1, 2]`` waypoints at ``dt``, and
``backend_rows`` takes any such array, so a learned front-end's rollouts plug in unchanged.
Metrics (``qp.metrics``) are sampled every r = 0.05 s for every method.
"""

from __future__ import annotations

import argparse
import functools
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

import qp
from envs import EnvParams, MultiRobotEnv, scenarios

__all__ = ["PAPER_TABLE_V", "backend_rows", "markdown_table", "rollout_waypoints"]

METRICS = ("cost_comfort", "cost_smooth", "cost_energy", "path_length")
LABELS = {
    "polyline": "Original Wpts (polyline)",
    "cubic_spline": "Cubic Spline",
    "min_snap": "Minimal Snap",
    "min_snap_corridor": "Ours (min snap + safety zone)",
}
PAPER_TABLE_V = {  # Table V of the paper (its discretization is not given)
    "polyline": (1.053e-2, -28.955, 5.489, 2.081),
    "cubic_spline": (1.886e-5, -51.558, 14.298, 2.945),
    "min_snap": (1.501e-5, -109.914, 0.278, 2.945),
    "min_snap_corridor": (1.201e-6, -107.171, 0.018, 2.824),
}


@functools.lru_cache(maxsize=8)
def _scan_fn(params: EnvParams, steps: int, policy_act: Callable) -> Callable:
    env = MultiRobotEnv()

    @jax.jit
    def scan(obs, state):
        def body(carry, _):
            obs, state = carry
            obs, state, *_ = env.step_env(jax.random.PRNGKey(0), state, policy_act(obs), params)
            return (obs, state), state.pos

        _, pos = jax.lax.scan(body, (obs, state), None, length=steps)
        return pos  # [steps, n, 2]

    return scan


def rollout_waypoints(
    starts: jax.Array,
    goals: jax.Array,
    params: EnvParams | None = None,
    policy_act: Callable | None = None,
    steps: int = 50,
) -> np.ndarray:
    """Front-end waypoints: positions of a ``steps``-step rollout, ``[n_robots, steps + 1, 2]``.

    ``policy_act(obs [n, obs_dim]) -> action [n, 2]``; default the scripted policy. One waypoint
    per world step (``params.dt`` apart), the start included.
    """
    from masac_jax.scripted import ScriptedPolicy

    params = params or EnvParams(num_robots=int(np.shape(starts)[0]))
    if policy_act is None:
        policy_act = ScriptedPolicy(params).act
    obs, state = MultiRobotEnv().reset_to(starts, goals, params)
    pos = _scan_fn(params, steps, policy_act)(obs, state)
    return np.concatenate([np.asarray(starts, np.float32)[None], np.asarray(pos)], 0).transpose(
        1, 0, 2
    )


def backend_rows(
    waypoints: np.ndarray, dt: float, interval: float = qp.metrics.DEFAULT_INTERVAL, **options
) -> dict[str, dict[str, np.ndarray]]:
    """Every method on ``waypoints`` ``[..., n_robots, T+1, 2]``: per method, each metric per
    robot (``[..., n_robots]``) plus ``min_separation`` (``[...]``, continuous trajectories),
    ``max_violation`` and ``fallback``."""
    out = {}
    for method in qp.METHODS:
        tr = qp.smooth(waypoints, dt, method=method, **options)
        row = {k: np.asarray(v) for k, v in qp.trajectory_metrics(tr, interval).items()}
        row["min_separation"] = np.asarray(qp.min_pairwise_distance(tr))
        row["max_violation"] = np.asarray(tr.status.max_violation)
        row["fallback"] = np.asarray(tr.status.fallback)
        out[method] = row
    return out


def markdown_table(rows: dict[str, dict[str, np.ndarray]], waypoint_sep: float) -> str:
    """Means over robots (and scenes) of each metric, one line per method."""
    head = (
        "| Method | cost_comfort | cost_smooth | cost_energy | L_distance (m) | "
        "min separation (m) | max violation | fallbacks |\n|---|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for method, r in rows.items():
        lines.append(
            f"| {LABELS[method]} | {r['cost_comfort'].mean():.3e} | "
            f"{r['cost_smooth'].mean():.2f} | "
            f"{r['cost_energy'].mean():.3f} | {r['path_length'].mean():.3f} | "
            f"{r['min_separation'].min():.3f} | {r['max_violation'].max():.2f} | "
            f"{int(r['fallback'].sum())}/{r['fallback'].size} |"
        )
    lines.append(f"\nWaypoints' own minimum separation: {waypoint_sep:.3f} m.")
    return "\n".join(lines)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawTextHelpFormatter)
    ap.add_argument("--scenes", type=int, default=20, help="random scenes to average over")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    params = EnvParams()
    t0 = time.perf_counter()

    wp = rollout_waypoints(*scenarios.crossing(), params)  # [3, 51, 2]
    rows = backend_rows(wp, params.dt)
    sep = float(qp.min_pairwise_distance(jnp.asarray(wp)))
    print(f"## Table V, crossing scene (3 robots, {wp.shape[1]} waypoints, dt = {params.dt} s)\n")
    print(markdown_table(rows, sep))

    keys = jax.random.split(jax.random.PRNGKey(args.seed), args.scenes)
    wps = np.stack([rollout_waypoints(*scenarios.random(k), params) for k in keys])
    rows = backend_rows(wps, params.dt)
    sep = float(np.min(np.asarray(qp.min_pairwise_distance(jnp.asarray(wps)))))
    print(f"\n## Table V, {args.scenes} random scenes (3 robots each), means over robots\n")
    print(markdown_table(rows, sep))

    print("\n## The paper's Table V (its discretization is not given)\n")
    print(
        "| Method | cost_comfort | cost_smooth | cost_energy | L_distance |\n|---|---|---|---|---|"
    )
    for method, vals in PAPER_TABLE_V.items():
        print(
            f"| {LABELS[method]} | {vals[0]:.3e} | {vals[1]:.3f} | {vals[2]:.3f} | {vals[3]:.3f} |"
        )
    print(f"\n({time.perf_counter() - t0:.1f} s)")


if __name__ == "__main__":
    main()
