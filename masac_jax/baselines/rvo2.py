"""Optimal reciprocal collision avoidance (ORCA), a pure-JAX port of RVO2 2.0.3 (no world).

This is the core of the paper's "ideal" baseline (Section IV): every robot knows the position and
velocity of every other robot (perfect sensing) and all robots run the same reciprocal rule. It
needs nothing but JAX: :mod:`masac_jax.baselines.orca` adapts it to the project's world. The port
follows RVO2's ``Agent::computeNewVelocity`` and its ``linearProgram1/2/3`` line by line, in
float32 and in the same operation order (RVO2 divides a vector by multiplying with the
reciprocal; so does this):

- each neighbour contributes one ORCA half-plane, built from the truncated velocity obstacle (the
  cut-off circle of radius ``2 r / tau`` around ``p_rel / tau`` and the two legs), or, when the two
  discs already overlap, from the cut-off circle of the time step;
- ``linearProgram2``: the incremental 2-D linear program for the velocity closest to the preferred
  one inside the speed disc (``linearProgram1`` solves each 1-D sub-problem on a line);
- ``linearProgram3``: when that is infeasible, the velocity that minimizes the largest penetration
  of the half-planes from the line where ``linearProgram2`` failed on.

No obstacles (RVO2's obstacle lines are not ported). Neighbours are ordered as RVO2's kd-tree
reports them for teams of up to ten robots (one leaf): by squared distance, ties by index, within
``neighbor_dist``, at most ``max_neighbors``. Shapes are static (the loops are ``lax.fori_loop``
over a fixed number of line slots with masks), the per-robot computation is vectorized with
``vmap``, and everything can be batched over scenes with a further ``vmap`` and jitted.

Holonomic robots, RVO2's own model: velocities are set directly, ``p <- p + v dt``, exactly RVO2's
``doStep`` (:func:`holonomic_step`, :func:`rollout_holonomic`).

The preferred velocity follows RVO2's examples (``Circle.cc``): the goal vector, shortened to
``pref_speed`` (default ``max_speed``) when longer; with ``goal_gain = 1`` the vector itself, in
m/s, when shorter.

Exactly symmetric scenes deadlock, as in RVO2: the reciprocal rule keeps every velocity on the
symmetry axis, so the robots of an exact circle swap (3 or more robots) meet in a ring at the
centre and stop. ``symmetry_breaking`` adds the usual perturbation of the preferred velocity
(RVO2's ``Blocks.cc``: random, 1e-4 m/s; or a deterministic lean to the right). How much is
needed depends on the scene: the 4-robot swap with ``time_horizon = 0.5`` resolves with 1e-3
(right) or 1e-2 (random); with longer horizons the ring jam is a stable local minimum that no
small perturbation undoes.

Precision: jitted on CPU, XLA contracts multiply-adds into FMA, so results differ from RVO2 by a
few ulp; the tests hold step-for-step velocities to 1e-4 of RVO2's (in rare ill-conditioned
``linearProgram3`` cases the velocity moves by up to ~1e-3 at an equal objective). Without FMA
(``XLA_FLAGS=--xla_cpu_max_isa=AVX``) the port reproduces RVO2 bit for bit (tested).

Example::

    import jax.numpy as jnp
    from masac_jax.baselines.rvo2 import ORCAConfig, rollout_holonomic

    starts = jnp.array([[-0.7, -0.5], [0.7, -0.5], [0.0, 0.75]])
    cfg = ORCAConfig(radius=0.15, max_speed=1.0, time_horizon=2.0, time_step=0.1)
    traj = rollout_holonomic(starts, -starts, cfg, num_steps=50)  # traj.pos [51, 3, 2]
"""

from __future__ import annotations

import dataclasses
import functools
import math
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "RVO_EPSILON",
    "HolonomicRollout",
    "ORCAConfig",
    "ORCASolution",
    "holonomic_step",
    "linear_program2",
    "linear_program3",
    "orca_lines",
    "orca_solve",
    "orca_velocities",
    "preferred_velocity",
    "rollout_holonomic",
]

RVO_EPSILON = 1e-5
"""RVO2's tolerance for (almost) parallel lines."""

_SYMMETRY_MODES = ("right", "random")


@dataclasses.dataclass(frozen=True)
class ORCAConfig:
    """ORCA parameters, one set shared by all robots (RVO2's agent defaults). Hashable: pass it as
    a static argument. Out-of-range values raise ``ValueError`` at construction, before tracing."""

    radius: float = 0.15
    """Robot radius in metres, > 0; two robots collide when centres are closer than ``2 radius``."""
    max_speed: float = 1.0
    """Radius of the speed disc the new velocity is chosen in (m/s), > 0."""
    time_horizon: float = 2.0
    """ORCA's tau (s), finite and > 0: velocities must be collision-free for this long."""
    neighbor_dist: float = math.inf
    """Only robots whose centres are closer than this are neighbours (m), > 0; ``inf`` (default):
    every other robot, perfect sensing. RVO2's ``neighborDist``."""
    max_neighbors: int | None = None
    """At most this many nearest neighbours (int >= 0); ``None`` (default): every other robot.
    RVO2's ``maxNeighbors``."""
    time_step: float = 0.1
    """Simulation step (s), > 0: the integration step in holonomic mode and the cut-off time of
    the half-plane between robots that already overlap (RVO2's ``timeStep``)."""
    pref_speed: float | None = None
    """Longest preferred velocity (m/s), > 0; ``None``: ``max_speed``."""
    goal_gain: float = 1.0
    """Preferred velocity ``goal_gain * (goal - p)`` (1/s), > 0, shortened to ``pref_speed``.
    The default 1 is RVO2's example convention (the goal vector itself, capped)."""
    symmetry_breaking: float = 0.0
    """Size (m/s) of the preferred-velocity perturbation that breaks exact symmetries, >= 0.
    0 (default): none, exact RVO2 semantics; RVO2's examples use 1e-4."""
    symmetry_mode: str = "right"
    """``"right"``: deterministic, ``symmetry_breaking`` along the right-hand normal of the
    preferred velocity (every robot leans right; nothing at the goal). ``"random"``: as RVO2's
    ``Blocks.cc``, a uniform random direction and a length uniform in ``[0, symmetry_breaking]``,
    drawn from the key passed to the step (a key is then required)."""

    def __post_init__(self) -> None:
        def number(name: str) -> float:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(
                value, int | float | np.integer | np.floating
            ):
                raise TypeError(f"ORCAConfig.{name} must be a number, got {type(value).__name__}")
            return float(value)

        def positive(name: str, finite: bool = True) -> None:
            v = number(name)
            if not (v > 0) or (finite and not math.isfinite(v)):
                want = "finite and > 0" if finite else "> 0 (inf allowed)"
                raise ValueError(f"ORCAConfig.{name} must be {want}, got {getattr(self, name)!r}")

        for name in ("radius", "max_speed", "time_horizon", "time_step", "goal_gain"):
            positive(name)
        positive("neighbor_dist", finite=False)
        if self.pref_speed is not None:
            positive("pref_speed")
        eps = number("symmetry_breaking")
        if not (eps >= 0) or not math.isfinite(eps):
            raise ValueError(f"ORCAConfig.symmetry_breaking must be finite and >= 0, got {eps!r}")
        if self.symmetry_mode not in _SYMMETRY_MODES:
            raise ValueError(
                f"ORCAConfig.symmetry_mode must be one of {list(_SYMMETRY_MODES)}, "
                f"got {self.symmetry_mode!r}"
            )
        m = self.max_neighbors
        if m is not None:
            if isinstance(m, bool) or not isinstance(m, int | np.integer):
                raise TypeError(f"ORCAConfig.max_neighbors must be an int or None, got {m!r}")
            if m < 0:
                raise ValueError(f"ORCAConfig.max_neighbors must be >= 0 or None, got {m!r}")

    @property
    def preferred_speed(self) -> float:
        return self.max_speed if self.pref_speed is None else float(self.pref_speed)

    def num_slots(self, num_robots: int) -> int:
        """Static number of neighbour (line) slots for a team of ``num_robots``."""
        m = num_robots - 1
        return m if self.max_neighbors is None else min(m, int(self.max_neighbors))


# --------------------------------------------------------------------------- vector helpers
def _det(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def _dot(a: jax.Array, b: jax.Array) -> jax.Array:
    return a[..., 0] * b[..., 0] + a[..., 1] * b[..., 1]


def _normalize(v: jax.Array) -> jax.Array:
    """RVO2's ``normalize``: ``v * (1 / |v|)``; zero vectors stay zero instead of NaN."""
    n = jnp.sqrt(_dot(v, v))
    inv = 1.0 / jnp.where(n > 0, n, 1.0)
    return v * jnp.where(n > 0, inv, 0.0)[..., None]


# --------------------------------------------------------------------------- linear programs
def _linear_program1(
    dirs: jax.Array,
    points: jax.Array,
    mask: jax.Array,
    line_no: jax.Array,
    radius: jax.Array,
    opt_velocity: jax.Array,
    direction_opt: bool,
) -> tuple[jax.Array, jax.Array]:
    """RVO2's ``linearProgram1`` on line ``line_no`` against the active lines before it.

    Returns ``(ok, result)``. The sequential min/max over earlier lines is done at once: the
    bounds only tighten, so the final ones (and the failure test) are the same."""
    d, p = dirs[line_no], points[line_no]
    dot = _dot(p, d)
    disc = dot * dot + radius * radius - _dot(p, p)
    sq = jnp.sqrt(jnp.maximum(disc, 0.0))
    t_left = -dot - sq
    t_right = -dot + sq

    denom = _det(d[None], dirs)  # [M]
    numer = _det(dirs, (p[None] - points))  # [M]
    earlier = mask & (jnp.arange(dirs.shape[0]) < line_no)
    parallel = jnp.abs(denom) <= RVO_EPSILON
    t = numer / jnp.where(parallel, 1.0, denom)
    bound = earlier & ~parallel
    t_right = jnp.minimum(
        t_right, jnp.min(jnp.where(bound & (denom >= 0), t, jnp.inf), initial=jnp.inf)
    )
    t_left = jnp.maximum(
        t_left, jnp.max(jnp.where(bound & (denom < 0), t, -jnp.inf), initial=-jnp.inf)
    )
    fail = (disc < 0) | jnp.any(earlier & parallel & (numer < 0)) | (t_left > t_right)

    if direction_opt:
        t_opt = jnp.where(_dot(opt_velocity, d) > 0, t_right, t_left)
    else:
        t_opt = _dot(d, opt_velocity - p)
        t_opt = jnp.where(t_opt < t_left, t_left, jnp.where(t_opt > t_right, t_right, t_opt))
    return ~fail, p + t_opt * d


def linear_program2(
    dirs: jax.Array,
    points: jax.Array,
    mask: jax.Array,
    radius: Any,
    opt_velocity: jax.Array,
    direction_opt: bool = False,
) -> tuple[jax.Array, jax.Array, jax.Array]:
    """RVO2's ``linearProgram2``: the point of the disc ``|v| <= radius`` inside every active
    half-plane (left of ``point + t dir``) closest to ``opt_velocity`` (or, with
    ``direction_opt``, farthest along the unit vector ``opt_velocity``).

    ``dirs``, ``points``: ``[M, 2]``; ``mask``: ``[M]`` active lines. Returns ``(failed,
    fail_line, result)``: on failure, ``fail_line`` is the first line that could not be satisfied
    and ``result`` the optimum of the lines before it (RVO2's return value and result)."""
    radius = jnp.asarray(radius, jnp.float32)
    opt_velocity = jnp.asarray(opt_velocity, jnp.float32)
    m = dirs.shape[0]
    if direction_opt:
        result = opt_velocity * radius
    else:
        sq = _dot(opt_velocity, opt_velocity)
        result = jnp.where(sq > radius * radius, _normalize(opt_velocity) * radius, opt_velocity)

    def body(i, carry):
        result, failed, fail_line = carry
        violated = mask[i] & ~failed & (_det(dirs[i], points[i] - result) > 0)
        ok, new = _linear_program1(dirs, points, mask, i, radius, opt_velocity, direction_opt)
        result = jnp.where(violated & ok, new, result)
        now = violated & ~ok
        return result, failed | now, jnp.where(now, i, fail_line)

    init = (result, jnp.zeros((), bool), jnp.asarray(m, jnp.int32))
    if m == 0:
        return init[1], init[2], result
    result, failed, fail_line = jax.lax.fori_loop(0, m, body, init)
    return failed, fail_line, result


def linear_program3(
    dirs: jax.Array,
    points: jax.Array,
    mask: jax.Array,
    begin_line: jax.Array,
    radius: Any,
    result: jax.Array,
    num_hard: int = 0,
) -> jax.Array:
    """RVO2's ``linearProgram3``: starting from ``result``, the velocity in the disc that
    minimizes the largest signed distance into the half-planes ``begin_line..``.

    The first ``num_hard`` lines (static) are kept as hard constraints, as RVO2 keeps its
    ``numObstLines`` obstacle lines; the default 0 is RVO2 without obstacles."""
    radius = jnp.asarray(radius, jnp.float32)
    m = dirs.shape[0]
    if m == 0:
        return result
    idx = jnp.arange(m)
    hard = idx < num_hard  # [M]

    def body(i, carry):
        result, distance = carry
        di, pi = dirs[i], points[i]
        active = mask[i] & (i >= begin_line) & (_det(di, pi - result) > distance)
        determinant = _det(di[None], dirs)  # [M]
        parallel = jnp.abs(determinant) <= RVO_EPSILON
        same = _dot(di[None], dirs) > 0
        pmask = mask & (idx < i) & ~(parallel & same)
        s = _det(dirs, pi[None] - points) / jnp.where(parallel, 1.0, determinant)
        ppoint = jnp.where(parallel[:, None], 0.5 * (pi[None] + points), pi[None] + s[:, None] * di)
        pdir = _normalize(dirs - di[None])
        if num_hard:
            pmask = jnp.where(hard, mask, pmask)
            ppoint = jnp.where(hard[:, None], points, ppoint)
            pdir = jnp.where(hard[:, None], dirs, pdir)
        opt = jnp.stack([-di[1], di[0]])
        failed, _, new = linear_program2(pdir, ppoint, pmask, radius, opt, direction_opt=True)
        result = jnp.where(active & ~failed, new, result)
        distance = jnp.where(active, _det(di, pi - result), distance)
        return result, distance

    result, _ = jax.lax.fori_loop(0, m, body, (result, jnp.zeros((), jnp.float32)))
    return result


# --------------------------------------------------------------------------- ORCA lines
def _neighbors(pos: jax.Array, config: ORCAConfig) -> tuple[jax.Array, jax.Array]:
    """``[N, M]`` neighbour indices, nearest first (ties by index), and their validity."""
    n = pos.shape[0]
    m = config.num_slots(n)
    diff = pos[:, None, :] - pos[None, :, :]
    dist_sq = _dot(diff, diff)  # [N, N]
    within = dist_sq < jnp.float32(config.neighbor_dist) ** 2
    valid = within & ~jnp.eye(n, dtype=bool)
    key = jnp.where(valid, dist_sq, jnp.inf)
    order = jnp.argsort(key, axis=1, stable=True)[:, :m]
    return order, jnp.take_along_axis(valid, order, axis=1)


def orca_lines(
    pos_i: jax.Array,
    vel_i: jax.Array,
    pos_j: jax.Array,
    vel_j: jax.Array,
    config: ORCAConfig,
) -> tuple[jax.Array, jax.Array]:
    """Agent ORCA half-planes of robot ``i`` against neighbours ``j`` (``[M, 2]`` each), as in
    RVO2: returns ``(directions, points)``, the permitted side being left of each line."""
    f32 = jnp.float32
    rel_pos = pos_j - pos_i[None]
    rel_vel = vel_i[None] - vel_j
    dist_sq = _dot(rel_pos, rel_pos)
    comb = f32(2.0 * config.radius)
    comb_sq = comb * comb
    inv_th = f32(1.0) / f32(config.time_horizon)
    rx, ry = rel_pos[:, 0], rel_pos[:, 1]

    # No collision: project on the cut-off circle or on a leg.
    w = rel_vel - inv_th * rel_pos
    w_len_sq = _dot(w, w)
    dotp = _dot(w, rel_pos)
    on_circle = (dotp < 0) & (dotp * dotp > comb_sq * w_len_sq)
    w_len = jnp.sqrt(w_len_sq)
    unit_w = w * (1.0 / jnp.where(w_len > 0, w_len, 1.0))[:, None]
    dir_circle = jnp.stack([unit_w[:, 1], -unit_w[:, 0]], axis=-1)
    u_circle = (comb * inv_th - w_len)[:, None] * unit_w

    leg = jnp.sqrt(jnp.maximum(dist_sq - comb_sq, 0.0))
    inv_d = (1.0 / jnp.where(dist_sq > 0, dist_sq, 1.0))[:, None]
    left_leg = jnp.stack([rx * leg - ry * comb, rx * comb + ry * leg], axis=-1) * inv_d
    right_leg = -(jnp.stack([rx * leg + ry * comb, -rx * comb + ry * leg], axis=-1) * inv_d)
    dir_leg = jnp.where((_det(rel_pos, w) > 0)[:, None], left_leg, right_leg)
    u_leg = _dot(rel_vel, dir_leg)[:, None] * dir_leg - rel_vel

    # Collision: project on the cut-off circle of the time step.
    inv_ts = f32(1.0) / f32(config.time_step)
    w2 = rel_vel - inv_ts * rel_pos
    w2_len = jnp.sqrt(_dot(w2, w2))
    unit_w2 = w2 * (1.0 / jnp.where(w2_len > 0, w2_len, 1.0))[:, None]  # RVO2: NaN at w2 = 0
    dir_hit = jnp.stack([unit_w2[:, 1], -unit_w2[:, 0]], axis=-1)
    u_hit = (comb * inv_ts - w2_len)[:, None] * unit_w2

    apart = (dist_sq > comb_sq)[:, None]
    circle = on_circle[:, None]
    direction = jnp.where(apart, jnp.where(circle, dir_circle, dir_leg), dir_hit)
    u = jnp.where(apart, jnp.where(circle, u_circle, u_leg), u_hit)
    point = vel_i[None] + 0.5 * u
    return direction, point


def _new_velocity(
    i: jax.Array,
    pos: jax.Array,
    vel: jax.Array,
    pref: jax.Array,
    nbr: jax.Array,
    valid: jax.Array,
    config: ORCAConfig,
):
    dirs, points = orca_lines(pos[i], vel[i], pos[nbr], vel[nbr], config)
    failed, fail_line, result = linear_program2(dirs, points, valid, config.max_speed, pref[i])
    return dirs, points, failed, fail_line, result


class ORCASolution(NamedTuple):
    velocity: jax.Array  # [N, 2] new velocities
    directions: jax.Array  # [N, M, 2] ORCA half-plane directions (permitted side on the left)
    points: jax.Array  # [N, M, 2] points on the half-plane boundaries
    valid: jax.Array  # [N, M] which line slots hold a neighbour
    neighbors: jax.Array  # [N, M] neighbour index of each slot, nearest first
    infeasible: jax.Array  # [N] linearProgram2 failed, the linearProgram3 fallback was used


def _solve(pos: jax.Array, vel: jax.Array, pref_vel: jax.Array, config: ORCAConfig) -> ORCASolution:
    pos = jnp.asarray(pos, jnp.float32)
    vel = jnp.asarray(vel, jnp.float32)
    pref_vel = jnp.asarray(pref_vel, jnp.float32)
    n = pos.shape[0]
    nbr, valid = _neighbors(pos, config)
    dirs, points, failed, fail_line, result = jax.vmap(
        _new_velocity, (0, None, None, None, 0, 0, None)
    )(jnp.arange(n), pos, vel, pref_vel, nbr, valid, config)

    def fallback(result):
        lp3 = jax.vmap(linear_program3, (0, 0, 0, 0, None, 0))(
            dirs, points, valid, fail_line, config.max_speed, result
        )
        return jnp.where(failed[:, None], lp3, result)

    # Unbatched, linearProgram3 runs only when some robot needs it (batched: a select).
    velocity = jax.lax.cond(failed.any(), fallback, lambda r: r, result)
    return ORCASolution(velocity, dirs, points, valid, nbr, failed)


def _orca_velocities(
    pos: jax.Array, vel: jax.Array, pref_vel: jax.Array, config: ORCAConfig
) -> jax.Array:
    return _solve(pos, vel, pref_vel, config).velocity


@functools.partial(jax.jit, static_argnames=("config",))
def orca_velocities(
    pos: jax.Array, vel: jax.Array, pref_vel: jax.Array, config: ORCAConfig
) -> jax.Array:
    """ORCA's new velocities ``[N, 2]`` for all robots (RVO2's ``computeNewVelocity``).

    ``pos``, ``vel``: current positions and velocities ``[N, 2]``; ``pref_vel``: preferred
    velocities ``[N, 2]`` (see :func:`preferred_velocity`). vmap over scenes for a batch."""
    return _orca_velocities(pos, vel, pref_vel, config)


@functools.partial(jax.jit, static_argnames=("config",))
def orca_solve(
    pos: jax.Array, vel: jax.Array, pref_vel: jax.Array, config: ORCAConfig
) -> ORCASolution:
    """:func:`orca_velocities` with its working: the half-planes, neighbours, and which robots
    needed the linearProgram3 fallback (for plots and diagnostics)."""
    return _solve(pos, vel, pref_vel, config)


def _perturbation(pref: jax.Array, config: ORCAConfig, key: jax.Array | None) -> jax.Array:
    eps = config.symmetry_breaking
    if eps == 0.0:
        return jnp.zeros_like(pref)
    if config.symmetry_mode == "right":
        unit = _normalize(pref)
        return eps * jnp.stack([unit[:, 1], -unit[:, 0]], axis=-1)
    if key is None:
        raise ValueError(
            'ORCAConfig(symmetry_mode="random") needs a PRNG key for the perturbation; '
            'pass key=... or use symmetry_mode="right"'
        )
    ka, kd = jax.random.split(key)
    ang = jax.random.uniform(ka, pref.shape[:1], maxval=2 * jnp.pi)
    length = jax.random.uniform(kd, pref.shape[:1], maxval=eps)
    return length[:, None] * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=-1)


@functools.partial(jax.jit, static_argnames=("config",))
def preferred_velocity(
    pos: jax.Array, goal: jax.Array, config: ORCAConfig, key: jax.Array | None = None
) -> jax.Array:
    """``goal_gain * (goal - pos)`` shortened to ``pref_speed``, plus the symmetry-breaking
    perturbation if enabled (RVO2's ``Circle.cc``/``Blocks.cc`` convention). ``[N, 2]``."""
    return _preferred_velocity(pos, goal, config, key)


def _preferred_velocity(
    pos: jax.Array, goal: jax.Array, config: ORCAConfig, key: jax.Array | None = None
) -> jax.Array:
    d = (jnp.asarray(goal, jnp.float32) - jnp.asarray(pos, jnp.float32)) * jnp.float32(
        config.goal_gain
    )
    s = jnp.float32(config.preferred_speed)
    sq = _dot(d, d)
    pref = jnp.where((sq > s * s)[:, None], _normalize(d) * s, d)
    return pref + _perturbation(pref, config, key)


# --------------------------------------------------------------------------- holonomic mode
@functools.partial(jax.jit, static_argnames=("config",))
def holonomic_step(
    pos: jax.Array,
    vel: jax.Array,
    goal: jax.Array,
    config: ORCAConfig,
    key: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """One RVO2 ``doStep``: new velocities for all robots, then ``p <- p + v time_step``."""
    pref = _preferred_velocity(pos, goal, config, key)
    new_vel = _orca_velocities(pos, vel, pref, config)
    return pos + new_vel * jnp.float32(config.time_step), new_vel


class HolonomicRollout(NamedTuple):
    pos: jax.Array  # [T + 1, N, 2] positions, the start first
    vel: jax.Array  # [T + 1, N, 2] velocities, the initial one first
    pref_vel: jax.Array  # [T, N, 2] preferred velocities used at each step


@functools.partial(jax.jit, static_argnames=("config", "num_steps"))
def rollout_holonomic(
    starts: jax.Array,
    goals: jax.Array,
    config: ORCAConfig,
    num_steps: int = 50,
    key: jax.Array | None = None,
    init_vel: jax.Array | None = None,
) -> HolonomicRollout:
    """``num_steps`` RVO2 steps from ``starts`` (zero initial velocity unless ``init_vel``)."""
    if not isinstance(num_steps, int) or num_steps < 0:
        raise ValueError(f"num_steps must be an int >= 0, got {num_steps!r}")
    pos0 = jnp.asarray(starts, jnp.float32)
    goals = jnp.asarray(goals, jnp.float32)
    vel0 = jnp.zeros_like(pos0) if init_vel is None else jnp.asarray(init_vel, jnp.float32)
    needs_key = config.symmetry_breaking > 0 and config.symmetry_mode == "random"
    if needs_key and key is None:
        _perturbation(pos0, config, None)  # raises the explanatory ValueError
    keys = jax.random.split(key, num_steps) if needs_key else jnp.zeros((num_steps,), jnp.int32)

    def step(carry, k):
        pos, vel = carry
        pref = _preferred_velocity(pos, goals, config, k if needs_key else None)
        new_vel = _orca_velocities(pos, vel, pref, config)
        pos = pos + new_vel * jnp.float32(config.time_step)
        return (pos, new_vel), (pos, new_vel, pref)

    _, (p, v, pref) = jax.lax.scan(step, (pos0, vel0), keys)
    return HolonomicRollout(
        pos=jnp.concatenate([pos0[None], p]), vel=jnp.concatenate([vel0[None], v]), pref_vel=pref
    )
