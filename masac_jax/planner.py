"""The hybrid planner of Fig. 1: decentralized front-end waypoints, then back-end smoothing.

``HybridPlanner(frontend, backend).plan(starts, goals)`` rolls the front-end out in the world
(one waypoint per ``dt``), turns each robot's waypoints into a smooth trajectory with ``qp.smooth``
and reports the front-end metrics (Table III), the back-end metrics (Table V), the solver status and
the minimum pairwise distance of the smooth trajectories. Scenes are batched and everything after
input validation is one jitted program per input shape.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import qp
from envs import EnvParams, validate_params, validate_scene
from masac_jax.evaluate import episode_metrics, rollout
from masac_jax.policy import Policy, load_pretrained
from qp.metrics import DEFAULT_INTERVAL as METRIC_INTERVAL
from qp.metrics import sample_times

DENSE_INTERVAL = 0.01  # seconds between samples of the smooth-trajectory separation check

__all__ = ["HybridPlanner", "PlanResult", "hold_at_goal"]


@struct.dataclass
class PlanResult:
    """Outputs of ``HybridPlanner.plan`` for ``B`` scenes of ``N`` robots (``B`` absent for one)."""

    waypoints: jax.Array  # [B, N, T+1, 2] front-end waypoints (held at the goal once reached)
    trajectory: qp.Trajectory  # batched [B, N]: evaluate(t) -> [B, N, len(t), 2]
    frontend: dict[str, jax.Array]  # Table III metrics per scene, each [B]
    backend: dict[str, jax.Array]  # Table V metrics per robot, each [B, N]
    status: qp.SolveStatus  # back-end solver status per robot, each [B, N]
    min_distance_waypoints: jax.Array  # [B] smallest pairwise distance of the sampled polylines
    min_distance_smooth: jax.Array  # [B] smallest pairwise distance of the smooth trajectories
    dt: float = struct.field(pytree_node=False, default=0.1)

    def sample(self, t: jax.Array, derivative: int = 0) -> jax.Array:
        """Positions (or a derivative) at absolute times ``t``: ``[B, N, len(t), 2]``."""
        return self.trajectory.evaluate(jnp.asarray(t), derivative)


def hold_at_goal(
    pos: jax.Array, reached: jax.Array, goal: jax.Array, settle_steps: int = 5
) -> jax.Array:
    """Waypoints ``[N, T+1, 2]``: each robot's positions until it first reaches its goal, then a
    straight glide onto the goal over ``settle_steps`` steps, then the goal itself, so the
    trajectory ends at rest on the goal instead of hovering around it (our choice: the paper does
    not say how a robot that has arrived is handled)."""
    t = reached.shape[0]
    ever = reached.any(axis=0)
    first = jnp.where(ever, jnp.argmax(reached, axis=0) + 1, t + 1)  # [N] waypoint index
    idx = jnp.arange(t + 1)[:, None]  # [T+1, 1]
    at_reach = pos[jnp.minimum(first, t), jnp.arange(pos.shape[1])]  # [N, 2]
    w = jnp.clip(1.0 - (idx - first[None]) / settle_steps, 0.0, 1.0)[..., None]  # [T+1, N, 1]
    glide = goal[None] + w * (at_reach - goal)[None]
    held = jnp.where((idx >= first[None])[..., None], glide, pos)  # [T+1, N, 2]
    return jnp.swapaxes(held, 0, 1)


def _as_controller(frontend: Any, params: EnvParams) -> Callable:
    """A rollout controller ``(key, obs, state) -> action [N, 2]`` from any front-end."""
    from masac_jax.orca import ORCAController

    if isinstance(frontend, Policy):
        return frontend.controller
    if isinstance(frontend, ORCAController):  # perfect sensing: reads the full state
        return lambda key, obs, state: frontend(key, obs, state, params)
    if not callable(frontend):
        raise TypeError(
            f"frontend must be a Policy, an ORCA controller or a callable mapping "
            f"observations to actions, got {type(frontend).__name__}"
        )
    return lambda key, obs, state: frontend(obs)


class HybridPlanner:
    """Front-end + back-end, configurable independently.

    Args:
      frontend: a ``Policy`` (default: ``load_pretrained()``), an ORCA world-mode controller
        (``masac_jax.orca``; perfect sensing), or any callable ``obs [N, obs_dim] -> [N, 2]``.
      backend: one of ``qp.METHODS`` (default ``min_snap_corridor``, the paper's method).
      backend_options: keyword options for ``qp.smooth``, problem or solver ones
        (``half_length=0.05``, ``separation_margin=0.02``, ...); ``dynamics=False,
        separation=False`` gives the paper's corridor QP without the world's rows.
      solver: the corridor QP solver, one of ``qp.SOLVERS`` (default: ``qp.SolverOptions``'s).
      env: world parameters other than the team size (default: the policy's observation options
        on the default world); ``num_robots`` is taken from the scene.
      team_sizes: the team sizes the front-end serves (default: any size >= 1).
      hold_goal: replace a robot's waypoints after it first reaches its goal by the goal.
    """

    def __init__(
        self,
        frontend: Any = None,
        backend: str = "min_snap_corridor",
        backend_options: dict[str, Any] | None = None,
        env: dict[str, Any] | None = None,
        team_sizes: tuple[int, ...] | None = None,
        hold_goal: bool = True,
        solver: str | None = None,
    ):
        if backend not in qp.METHODS:
            raise ValueError(f"backend must be one of {qp.METHODS}, got {backend!r}")
        self.frontend = load_pretrained() if frontend is None else frontend
        self.backend = backend
        self.backend_options = dict(backend_options or {})
        if solver is not None:
            self.backend_options["solver"] = solver
        self.options, self.solver_options = qp.split_overrides(**self.backend_options)
        self.env_overrides = dict(env or {})
        self.team_sizes = team_sizes
        self.hold_goal = hold_goal
        self._compiled: dict[tuple[int, int], Callable] = {}
        self.traces = 0  # how many times the plan program was traced (one per input shape)

    def env_params(self, num_robots: int) -> EnvParams:
        if isinstance(self.frontend, Policy):
            return self.frontend.env_params(num_robots, **self.env_overrides)
        return EnvParams(num_robots=num_robots, **self.env_overrides)

    def _check(self, starts: Any, goals: Any) -> tuple[np.ndarray, np.ndarray, bool]:
        s = np.asarray(starts, np.float64)
        g = np.asarray(goals, np.float64)
        if s.shape != g.shape:
            raise ValueError(
                f"starts and goals must have the same shape, got {list(s.shape)} "
                f"and {list(g.shape)}"
            )
        if s.ndim not in (2, 3) or s.shape[-1] != 2:
            raise ValueError(
                f"starts must be [n_robots, 2] or [batch, n_robots, 2], got {list(s.shape)}"
            )
        single = s.ndim == 2
        s, g = (s[None], g[None]) if single else (s, g)
        n = s.shape[1]
        if n < 1 or (self.team_sizes is not None and n not in self.team_sizes):
            raise ValueError(
                f"the front-end serves teams of {self.team_sizes or 'n >= 1'} robots, got {n}"
            )
        params = self.env_params(n)
        validate_params(params)
        for b in range(s.shape[0]):
            try:
                validate_scene(s[b], g[b], params)
            except ValueError as err:
                raise ValueError(f"scene {b}: {err}" if not single else str(err)) from None
        return s.astype(np.float32), g.astype(np.float32), single

    def _program(self, batch: int, n: int) -> Callable:
        key = (batch, n)
        if key not in self._compiled:
            params = self.env_params(n)
            controller = _as_controller(self.frontend, params)
            method, hold = self.backend, self.hold_goal
            total = float(params.dt) * int(params.episode_length)
            metric_times = jnp.asarray(sample_times(total, METRIC_INTERVAL), jnp.float32)
            dense_times = jnp.asarray(sample_times(total, DENSE_INTERVAL), jnp.float32)

            def one_scene(start, goal, k):
                r = rollout(controller, start, goal, params, k)
                wp = hold_at_goal(r.pos, r.reached, r.goal) if hold else jnp.swapaxes(r.pos, 0, 1)
                return wp, episode_metrics(r)

            def program(starts, goals, key):
                self.traces += 1
                keys = jax.random.split(key, starts.shape[0])
                wp, fm = jax.vmap(one_scene)(starts, goals, keys)
                # The plan must be drivable in this world and keep its robots apart; it ends with
                # the front-end's final velocity (zero for a robot at rest on its goal).
                end_vel = (wp[..., -1, :] - wp[..., -2, :]) / params.dt
                traj = qp.smooth(
                    wp,
                    params.dt,
                    method=method,
                    world=params,
                    end_vel=end_vel,
                    options=self.options,
                    solver_options=self.solver_options,
                )
                pts = traj.evaluate(metric_times)  # [B, N, M, 2] on Table V's grid
                dense = traj.evaluate(dense_times)
                return PlanResult(
                    waypoints=wp,
                    trajectory=traj,
                    frontend=fm,
                    backend={
                        "cost_comfort": qp.cost_comfort(pts),
                        "cost_smooth": qp.cost_smooth(pts),
                        "cost_energy": qp.cost_energy(pts, METRIC_INTERVAL),
                        "path_length": qp.path_length(pts),
                    },
                    status=traj.status,
                    min_distance_waypoints=qp.min_pairwise_distance(wp),
                    min_distance_smooth=qp.min_pairwise_distance(dense),
                    dt=float(params.dt),
                )

            self._compiled[key] = jax.jit(program)
        return self._compiled[key]

    def plan(self, starts: Any, goals: Any, key: jax.Array | None = None) -> PlanResult:
        """Plans one scene ``[N, 2]`` or a batch ``[B, N, 2]`` (see ``PlanResult``).

        Raises ``ValueError`` naming the robot (and scene) for mismatched shapes, non-finite
        values, starts or goals outside the arena, or starts closer than ``safe_distance``.
        """
        s, g, single = self._check(starts, goals)
        key = jax.random.PRNGKey(0) if key is None else key
        res = self._program(*s.shape[:2])(jnp.asarray(s), jnp.asarray(g), key)
        if single:
            res = jax.tree.map(lambda x: x[0], res)
        return res
