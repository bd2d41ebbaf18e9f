"""The hybrid planner of Fig. 1: decentralized front-end waypoints, then back-end smoothing.

``HybridPlanner(frontend, backend).plan(starts, goals)`` rolls the front-end out in the world
(one waypoint per ``dt``), turns each robot's waypoints into a smooth trajectory with ``qp.smooth``
and reports the front-end metrics (Table III), each robot's arrival, the back-end metrics
(Table V), the solver status and the minimum pairwise distance of the smooth trajectories.
``HybridPlanner.smooth(waypoints)`` runs the back-end alone on waypoints a user already has.
Scenes are batched and everything after input validation is jitted, two programs per input shape:
the front-end's rollouts and the back-end (which ``plan``, ``smooth`` and the stretching share).

A scene whose plan is not ``feasible`` on the front-end's timing (with the world's dynamics rows:
no drivable trajectory keeps every box, typically waypoints driven at the world's top speed) is
planned again with every segment of its team stretched by the first factor of ``retime`` that
makes it feasible (``PlanResult.time_scale``): the plan passes the same boxes, a little slower.
The whole team is stretched alike, so the separation rows still pair the robots' positions at
the same times. ``retime=()`` keeps the front-end's timing always (then such a scene keeps its
least-violating point, flagged).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable, Iterator
from pathlib import Path
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

import qp
from envs import EnvParams, validate_params, validate_scene
from masac_jax.evaluate import episode_metrics, rollout
from masac_jax.frontends import as_controller, load_frontend
from masac_jax.policy import Policy, load_pretrained
from qp.metrics import DEFAULT_INTERVAL as METRIC_INTERVAL
from qp.metrics import sample_times

DENSE_INTERVAL = 0.01  # seconds between samples of the smooth-trajectory separation check
RETIME = (1.1, 1.25, 1.5)
"""Default stretch factors tried, in order, on a scene whose plan is not feasible."""
PLAN_FORMAT = "masac_jax.PlanResult/1"
"""The ``format`` entry of a file written by ``PlanResult.save``."""

__all__ = [
    "PLAN_FORMAT",
    "RETIME",
    "HybridPlanner",
    "PlanResult",
    "Retry",
    "hold_at_goal",
    "retry_batch",
]


@struct.dataclass
class PlanResult:
    """Outputs of ``HybridPlanner.plan`` / ``smooth`` for ``B`` scenes of ``N`` robots (``B``
    absent for one scene). A pytree: ``jax.tree.map`` and indexing by scene work on it."""

    waypoints: jax.Array
    """``[B, N, T+1, 2]`` front-end waypoints, one every ``dt`` (held at the goal once reached)."""
    goals: jax.Array
    """``[B, N, 2]`` each robot's goal."""
    trajectory: qp.Trajectory
    """The smooth trajectories, batched ``[B, N]``: ``evaluate(t) -> [B, N, len(t), 2]``."""
    frontend: dict[str, jax.Array]
    """Table III metrics of the front-end episode, each ``[B]`` (empty for ``smooth``)."""
    backend: dict[str, jax.Array]
    """Table V metrics per robot trajectory, each ``[B, N]``, sampled every 0.05 s."""
    status: qp.SolveStatus
    """The back-end solver status per robot, each ``[B, N]`` (``trajectory.status``)."""
    arrival_step: jax.Array
    """``[B, N]`` int: the first step after which the robot is within ``goal_radius`` of its
    goal (Table III's convention: ``T`` if it never arrives, see ``reached``)."""
    reached: jax.Array
    """``[B, N]`` bool: the robot came within ``goal_radius`` of its goal."""
    min_distance_waypoints: jax.Array
    """``[B]`` smallest pairwise distance of the waypoints."""
    min_distance_smooth: jax.Array
    """``[B]`` smallest pairwise distance of the smooth trajectories, sampled every 0.01 s."""
    time_scale: jax.Array
    """``[B]`` the plan's time per front-end step, in units of ``dt``: 1 on the front-end's
    timing, a factor of ``HybridPlanner.retime`` where the scene was stretched to be drivable
    (waypoint ``k`` is then near time ``k dt time_scale``)."""
    dt: float = struct.field(pytree_node=False, default=0.1)
    """Seconds between waypoints."""
    arena_half_size: float = struct.field(pytree_node=False, default=1.0)
    """Half-size of the square arena the scene lives in (m)."""
    safe_distance: float = struct.field(pytree_node=False, default=0.3)
    """Centre distance below which two robots collide (m)."""
    goal_radius: float = struct.field(pytree_node=False, default=0.1)
    """Distance to the goal below which a robot has arrived (m)."""

    @property
    def duration(self) -> np.ndarray:
        """``[B]`` seconds each scene's plan lasts (``dt * T * time_scale``)."""
        return np.max(np.sum(np.asarray(self.trajectory.durations, np.float64), axis=-1), axis=-1)

    def sample(self, t: jax.Array, derivative: int = 0) -> jax.Array:
        """Positions (or a derivative) at absolute times ``t``: ``[B, N, len(t), 2]``."""
        return self.trajectory.evaluate(jnp.asarray(t), derivative)

    def to_numpy(self) -> PlanResult:
        """The same result with every array a NumPy array (on the host)."""
        return jax.tree.map(np.asarray, self)

    def _arrays(self) -> dict[str, np.ndarray]:
        r = self.to_numpy()
        out = {
            "waypoints": r.waypoints,
            "goals": r.goals,
            "arrival_step": r.arrival_step,
            "reached": r.reached,
            "min_distance_waypoints": r.min_distance_waypoints,
            "min_distance_smooth": r.min_distance_smooth,
            "time_scale": r.time_scale,
            "trajectory.coeffs": r.trajectory.coeffs,
            "trajectory.durations": r.trajectory.durations,
        }
        for f in dataclasses.fields(qp.SolveStatus):
            out[f"status.{f.name}"] = getattr(r.status, f.name)
        out.update({f"frontend.{k}": v for k, v in r.frontend.items()})
        out.update({f"backend.{k}": v for k, v in r.backend.items()})
        return out

    def save(self, path: str | Path, metadata: dict[str, Any] | None = None) -> Path:
        """Writes the result as JSON (every array with its dtype and shape, exactly) and returns
        the path. ``metadata``: any JSON-serializable dict stored beside it (``load`` skips it;
        ``json.load`` reads it)."""
        path = Path(path)
        arrays = {
            name: {"dtype": str(a.dtype), "shape": list(a.shape), "data": a.tolist()}
            for name, a in self._arrays().items()
        }
        doc = {
            "format": PLAN_FORMAT,
            "static": {
                "dt": self.dt,
                "arena_half_size": self.arena_half_size,
                "safe_distance": self.safe_distance,
                "goal_radius": self.goal_radius,
                "method": self.trajectory.method,
            },
            "arrays": arrays,
            "metadata": metadata or {},
        }
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps(doc, allow_nan=True))
        return path

    @classmethod
    def load(cls, path: str | Path) -> PlanResult:
        """A result written by ``save``, with NumPy arrays. Raises ``ValueError`` naming the file
        when it is not such a file or its solver-status fields differ from ``qp.SolveStatus``."""
        path = Path(path)
        try:
            doc = json.loads(path.read_text())
        except json.JSONDecodeError as err:
            raise ValueError(f"{path} is not a saved PlanResult: invalid JSON ({err})") from None
        if not isinstance(doc, dict) or doc.get("format") != PLAN_FORMAT:
            raise ValueError(f"{path} is not a saved PlanResult (format {PLAN_FORMAT!r})")
        arr = {
            name: np.asarray(a["data"], dtype=a["dtype"]).reshape(a["shape"])
            for name, a in doc["arrays"].items()
        }

        def group(prefix: str) -> dict[str, np.ndarray]:
            return {k[len(prefix) :]: v for k, v in arr.items() if k.startswith(prefix)}

        status = group("status.")
        want = {f.name for f in dataclasses.fields(qp.SolveStatus)}
        if set(status) != want:
            raise ValueError(
                f"{path}: solver status fields {sorted(status)} differ from qp.SolveStatus's "
                f"{sorted(want)}"
            )
        st = qp.SolveStatus(**status)
        static = doc["static"]
        return cls(
            waypoints=arr["waypoints"],
            goals=arr["goals"],
            trajectory=qp.Trajectory(
                coeffs=arr["trajectory.coeffs"],
                durations=arr["trajectory.durations"],
                status=st,
                method=static["method"],
            ),
            frontend=group("frontend."),
            backend=group("backend."),
            status=st,
            arrival_step=arr["arrival_step"],
            reached=arr["reached"],
            min_distance_waypoints=arr["min_distance_waypoints"],
            min_distance_smooth=arr["min_distance_smooth"],
            time_scale=arr.get("time_scale", np.ones(arr["min_distance_smooth"].shape, np.float32)),
            dt=static["dt"],
            arena_half_size=static["arena_half_size"],
            safe_distance=static["safe_distance"],
            goal_radius=static["goal_radius"],
        )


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


def _first_arrival(reached: jax.Array) -> tuple[jax.Array, jax.Array]:
    """``(arrival_step, ever)`` of ``reached [..., T, N]`` (within the goal after each step)."""
    t = reached.shape[-2]
    ever = reached.any(axis=-2)
    return jnp.where(ever, jnp.argmax(reached, axis=-2) + 1, t).astype(jnp.int32), ever


def _check_batch(name: str, x: np.ndarray, tail: tuple[int | None, ...]) -> None:
    """``x`` is ``[*tail]`` or ``[B, *tail]`` (``None``: any size) and finite."""
    ok = x.ndim in (len(tail), len(tail) + 1) and all(
        want is None or got == want
        for got, want in zip(x.shape[x.ndim - len(tail) :], tail, strict=True)
    )
    if not ok:
        dims = ", ".join("n" if w is None else str(w) for w in tail)
        raise ValueError(f"{name} must be [{dims}] or [batch, {dims}], got {list(x.shape)}")
    if not np.all(np.isfinite(x)):
        raise ValueError(f"{name} must be finite (found NaN or inf)")


@jax.jit
def _merge(old: dict[str, Any], new: dict[str, Any], take: jax.Array, mask: jax.Array):
    """``old`` (fields ``[B, ...]``) with scene ``b`` replaced by ``new``'s scene ``take[b]``
    (fields ``[bucket, ...]``) where ``mask[b]``: one program per pair of shapes, instead of an
    eager gather and scatter for each of the fields' arrays (docs/speed.md)."""

    def pick(a: jax.Array, b: jax.Array) -> jax.Array:
        m = mask.reshape(mask.shape + (1,) * (a.ndim - 1))
        return jnp.where(m, b[take], a)

    return jax.tree.map(pick, old, new)


class Retry(NamedTuple):
    """One solve of the stretching (``HybridPlanner.retries``)."""

    scale: float
    """The factor on ``dt``."""
    todo: np.ndarray
    """``[S]`` the scenes not feasible before it."""
    ok: np.ndarray
    """``[S]`` bool: those that it made feasible."""
    idx: np.ndarray
    """``[retry_batch(S)]`` the scenes it solved: ``todo``, padded with its first."""
    program: Callable
    """The back-end program at ``scale`` for ``idx``'s batch."""
    new: dict[str, Any]
    """Its back-end fields, ``[retry_batch(S), ...]``."""


def retry_batch(n: int) -> int:
    """The batch a retry of ``n`` scenes is padded to: the smallest of 1, 2, 3, 4, 6, 8, 12, ...
    (powers of two and three quarters of them) that holds ``n``, so that few shapes compile and
    at most a third of a retry is padding (a power of two alone wastes up to half: 66 scenes run
    as 96, not 128)."""
    n = int(n)
    if n < 1:
        raise ValueError(f"retry_batch needs n >= 1 scenes, got {n}")
    top = 1 << (n - 1).bit_length()
    return top * 3 // 4 if n <= top * 3 // 4 else top


def _check_retime(retime: Any) -> tuple[float, ...]:
    try:
        out = tuple(float(x) for x in retime)
    except TypeError:
        raise TypeError(f"retime must be a sequence of floats, got {retime!r}") from None
    if not all(np.isfinite(out)) or any(x <= 1.0 for x in out) or list(out) != sorted(set(out)):
        raise ValueError(f"retime must be increasing finite factors > 1, got {retime!r}")
    return out


class HybridPlanner:
    """Front-end + back-end, configurable independently.

    Args:
      frontend: a ``Policy`` (default: ``load_pretrained()``), a ``ScriptedPolicy``, an
        ``ORCAController`` (``masac_jax.baselines``; perfect sensing), any callable
        ``obs [N, obs_dim] -> [N, 2]``, or a name of ``masac_jax.frontends.FRONTENDS`` or a
        policy or run directory (``masac_jax.frontends.load_frontend``).
      backend: one of ``qp.METHODS`` (default ``min_snap_corridor``, the paper's method).
      backend_options: keyword options for ``qp.smooth``, problem or solver ones
        (``half_length=0.05``, ``separation_margin=0.02``, ...); ``dynamics=False,
        separation=False`` gives the paper's corridor QP without the world's rows; an unknown or bad
        one raises ``qp.smooth``'s ``ValueError`` here, naming it.
      solver: the corridor QP solver, one of ``qp.SOLVERS`` (default: ``qp.SolverOptions``'s).
      env: world parameters other than the team size (default: the policy's observation options
        on the default world); ``num_robots`` is taken from the scene.
      team_sizes: the team sizes the front-end serves (default: any size >= 1).
      hold_goal: replace a robot's waypoints after it first reaches its goal by a glide onto the
        goal (``hold_at_goal``).
      retime: increasing stretch factors (> 1) tried, in order, on a scene whose plan is not
        feasible (module doc; our choice, the paper keeps the front-end's timing); ``()`` never
        stretches. Only for ``min_snap_corridor`` with the world's dynamics rows.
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
        retime: tuple[float, ...] = RETIME,
    ):
        if backend not in qp.METHODS:
            raise ValueError(f"backend must be one of {qp.METHODS}, got {backend!r}")
        self.env_overrides = dict(env or {})
        if frontend is None:
            frontend = load_pretrained()
        elif isinstance(frontend, str | Path):
            frontend, _ = load_frontend(frontend, EnvParams(num_robots=1, **self.env_overrides))
        self.frontend = frontend
        self.backend = backend
        self.backend_options = dict(backend_options or {})
        if solver is not None:
            self.backend_options["solver"] = solver
        self.options, self.solver_options = qp.split_overrides(**self.backend_options)
        self.team_sizes = team_sizes
        self.hold_goal = hold_goal
        self.retime = _check_retime(retime)
        self._compiled: dict[tuple[str, int, int, float], Callable] = {}
        self.traces = 0  # how many times a program was traced (once per kind and input shape)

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
        params = self._team_params(s.shape[1])
        for b in range(s.shape[0]):
            try:
                validate_scene(s[b], g[b], params)
            except ValueError as err:
                raise ValueError(f"scene {b}: {err}" if not single else str(err)) from None
        return s.astype(np.float32), g.astype(np.float32), single

    def _team_params(self, n: int) -> EnvParams:
        if n < 1 or (self.team_sizes is not None and n not in self.team_sizes):
            raise ValueError(
                f"the front-end serves teams of {self.team_sizes or 'n >= 1'} robots, got {n}"
            )
        params = self.env_params(n)
        validate_params(params)
        return params

    def _backend(self, params: EnvParams, wp: jax.Array, scale: float = 1.0) -> dict[str, Any]:
        """The back-end on waypoints ``[B, N, T+1, 2]``, each segment lasting ``scale * dt``: the
        ``PlanResult`` fields it decides."""
        step = float(params.dt) * scale
        total = step * (wp.shape[-2] - 1)
        metric_times = jnp.asarray(sample_times(total, METRIC_INTERVAL), jnp.float32)
        dense_times = jnp.asarray(sample_times(total, DENSE_INTERVAL), jnp.float32)
        # The plan must be drivable in this world and keep its robots apart; it ends with the
        # front-end's final velocity (zero for a robot at rest on its goal).
        end_vel = (wp[..., -1, :] - wp[..., -2, :]) / step
        traj = qp.smooth(
            wp,
            step,
            method=self.backend,
            world=params,
            end_vel=end_vel,
            options=self.options,
            solver_options=self.solver_options,
        )
        pts = traj.evaluate(metric_times)  # [B, N, M, 2] on Table V's grid
        dense = traj.evaluate(dense_times)
        return {
            "trajectory": traj,
            "backend": {
                "cost_comfort": qp.cost_comfort(pts),
                "cost_smooth": qp.cost_smooth(pts),
                "cost_energy": qp.cost_energy(pts, METRIC_INTERVAL),
                "path_length": qp.path_length(pts),
            },
            "status": traj.status,
            "min_distance_smooth": qp.min_pairwise_distance(dense),
            "time_scale": jnp.full(wp.shape[:1], scale, jnp.float32),
        }

    def _result(self, front: dict[str, Any], single: bool) -> PlanResult:
        """The ``PlanResult`` of the fields of a ``"plan"`` or ``"smooth"`` program (``front``):
        the shared back-end program on its waypoints, then the stretching; one scene unbatched
        if ``single``."""
        batch, n = front["waypoints"].shape[:2]
        params = self.env_params(n)
        res = PlanResult(
            dt=float(params.dt),
            arena_half_size=float(params.arena_half_size),
            safe_distance=float(params.safe_distance),
            goal_radius=float(params.goal_radius),
            **front,
            **self._program("backend", batch, n)(front["waypoints"]),
        )
        res = self._retimed(res)
        return jax.tree.map(lambda x: x[0], res) if single else res

    def _retimed(self, res: PlanResult) -> PlanResult:
        """``res`` with every scene that is not feasible planned again on stretched time (the
        first factor of ``retime`` that makes it feasible; module doc)."""
        for r in self.retries(res.waypoints, res.status.feasible):
            if r.ok.any():
                take = np.zeros(res.waypoints.shape[0], np.int32)
                take[r.todo[r.ok]] = np.flatnonzero(r.ok)
                mask = np.zeros(res.waypoints.shape[0], bool)
                mask[r.todo[r.ok]] = True
                old = {k: getattr(res, k) for k in r.new}
                res = res.replace(**_merge(old, r.new, jnp.asarray(take), jnp.asarray(mask)))
        return res

    def retries(self, waypoints: jax.Array, feasible: jax.Array) -> Iterator[Retry]:
        """The stretching's solves of ``waypoints [B, N, T+1, 2]`` whose back-end gave
        ``feasible [B, N]``: for each factor of ``retime`` in turn, while scenes remain that are
        not feasible, the back-end on those scenes' waypoints at that factor, padded to
        ``retry_batch`` (none unless the back-end is ``min_snap_corridor`` with the world's
        dynamics). ``plan`` and ``smooth`` merge them (``_retimed``); ``bench_plan --breakdown``
        times them."""
        if not self.retime or self.backend != "min_snap_corridor" or not self.options.dynamics:
            return
        todo = np.flatnonzero(~np.asarray(feasible).all(axis=-1))
        n = waypoints.shape[1]
        for scale in self.retime:
            if todo.size == 0:
                return
            idx = np.concatenate([todo, np.full(retry_batch(todo.size) - todo.size, todo[0])])
            program = self._program("backend", idx.size, n, scale)
            new = program(waypoints[idx])
            ok = np.asarray(new["status"].feasible).all(axis=-1)[: todo.size]
            yield Retry(scale, todo, ok, idx, program, new)
            todo = todo[~ok]

    def _program(self, kind: str, batch: int, n: int, scale: float = 1.0) -> Callable:
        """The jitted program of one kind and input shape: ``"plan"`` (the front-end's rollouts:
        waypoints and their metrics), ``"smooth"`` (the same fields from given waypoints) or
        ``"backend"`` (``_backend`` on waypoints, each step ``scale`` times ``dt``), which
        ``plan``, ``smooth`` and the stretching share, so the back-end compiles once per shape."""
        key = (kind, batch, n, scale)
        if key not in self._compiled:
            params = self.env_params(n)
            hold = self.hold_goal

            def fields(wp, goals, frontend, reached):
                arrival, ever = _first_arrival(reached)
                return {
                    "waypoints": wp,
                    "goals": goals,
                    "frontend": frontend,
                    "arrival_step": arrival,
                    "reached": ever,
                    "min_distance_waypoints": qp.min_pairwise_distance(wp),
                }

            def one_scene(start, goal, k):
                r = rollout(as_controller(self.frontend, params), start, goal, params, k)
                wp = hold_at_goal(r.pos, r.reached, r.goal) if hold else jnp.swapaxes(r.pos, 0, 1)
                return wp, episode_metrics(r), r.reached

            def plan(starts, goals, key):
                self.traces += 1
                keys = jax.random.split(key, starts.shape[0])
                wp, fm, reached = jax.vmap(one_scene)(starts, goals, keys)
                return fields(wp, goals, fm, reached)

            def smooth(wp, goals):
                self.traces += 1
                d = jnp.linalg.norm(wp[..., 1:, :] - goals[..., None, :], axis=-1)  # [B, N, T]
                return fields(wp, goals, {}, jnp.swapaxes(d < params.goal_radius, -1, -2))

            def backend(wp):
                self.traces += 1
                return self._backend(params, wp, scale)

            self._compiled[key] = jax.jit(
                {"plan": plan, "smooth": smooth, "backend": backend}[kind]
            )
        return self._compiled[key]

    def plan(self, starts: Any, goals: Any, key: jax.Array | None = None) -> PlanResult:
        """Plans one scene ``[N, 2]`` or a batch ``[B, N, 2]`` (see ``PlanResult``).

        Raises ``ValueError`` naming the robot (and scene) for mismatched shapes, non-finite
        values, starts or goals outside the arena, or starts closer than ``safe_distance``.
        """
        s, g, single = self._check(starts, goals)
        return self._result(self._front_end(s, g, key), single)

    def front_end(self, starts: Any, goals: Any, key: jax.Array | None = None) -> dict[str, Any]:
        """The front-end alone, as ``plan`` runs it, without the back-end: ``waypoints``,
        ``goals``, ``frontend`` (its ``episode_metrics``), ``arrival_step``, ``reached`` and
        ``min_distance_waypoints`` of one scene ``[N, 2]`` or a batch ``[B, N, 2]``; the same
        input checks as ``plan``."""
        s, g, single = self._check(starts, goals)
        front = self._front_end(s, g, key)
        return jax.tree.map(lambda x: x[0], front) if single else front

    def _front_end(self, s: np.ndarray, g: np.ndarray, key: jax.Array | None) -> dict[str, Any]:
        key = jax.random.PRNGKey(0) if key is None else key
        return self._program("plan", *s.shape[:2])(jnp.asarray(s), jnp.asarray(g), key)

    def smooth(self, waypoints: Any, goals: Any = None) -> PlanResult:
        """The back-end alone on waypoints a user already has: ``[N, T+1, 2]`` (one every
        ``dt`` of the planner's world) or a batch ``[B, N, T+1, 2]``.

        ``goals`` ``[N, 2]`` / ``[B, N, 2]`` (default: each robot's last waypoint) set
        ``arrival_step`` and ``reached`` (the first waypoint within ``goal_radius``);
        ``PlanResult.frontend`` is empty. Raises ``ValueError`` naming the argument for a bad
        shape or non-finite values.
        """
        w = np.asarray(waypoints, np.float64)
        _check_batch("waypoints", w, (None, None, 2))
        if w.shape[-2] < 2:
            raise ValueError(f"waypoints needs at least two waypoints, got {w.shape[-2]}")
        g = w[..., -1, :] if goals is None else np.asarray(goals, np.float64)
        _check_batch("goals", g, (w.shape[-3], 2))
        if g.shape != w.shape[:-2] + (2,):
            raise ValueError(
                f"goals must be {list(w.shape[:-2]) + [2]} for waypoints {list(w.shape)}, got "
                f"{list(g.shape)}"
            )
        single = w.ndim == 3
        w, g = (w[None], g[None]) if single else (w, g)
        self._team_params(w.shape[1])
        front = self._program("smooth", *w.shape[:2])(
            jnp.asarray(w, jnp.float32), jnp.asarray(g, jnp.float32)
        )
        return self._result(front, single)
