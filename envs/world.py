"""The multi-robot point-mass world of Section II-B, as a stateless gymnax-style environment.

Robots are a leading array axis of ``num_robots`` *slots*. An episode's team may fill only the
first ``n`` slots (``EnvState.active``): an inactive slot takes no part in the dynamics, the
observations, the rewards, the collisions or the metrics, so one compiled program serves every team
size up to the slot count. Dynamics are the multi-agent particle environments' double integrator;
the reward is Eq. (13); the local observation is Eq. (11) in one of two readings (``obs_mode``);
the global state for the centralized critic is Eq. (12).
"""

from __future__ import annotations

import math
from typing import Any, Literal

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import scenarios as _scen
from envs._ops import only_where, sq_length

__all__ = [
    "OBS_MODES",
    "EnvParams",
    "EnvState",
    "MultiRobotEnv",
    "obs_dim",
    "obs_layout",
    "validate_params",
    "validate_scene",
]

OBS_MODES = ("relative", "paper")
MIRRORS = np.array(
    [[[1, 0], [0, -1]], [[0, 1], [1, 0]], [[-1, 0], [0, 1]], [[0, -1], [-1, 0]]], np.float32
)
"""The reflections of a mirror scene (``EnvParams.mirror_fraction``), ``[4, 2, 2]``: across the
x axis, the diagonal y = x, the y axis and the diagonal y = -x, the square arena's symmetry
lines."""
ROTATIONS = np.array(
    [[[1, 0], [0, 1]], [[0, -1], [1, 0]], [[-1, 0], [0, -1]], [[0, 1], [-1, 0]]], np.float32
)
"""The turns of a lane scene (``EnvParams.lane_fraction``), ``[4, 2, 2]``: by 0, 90, 180 and 270
degrees, the square arena's rotations."""


@struct.dataclass
class EnvParams:
    """World parameters. Fields marked static fix array shapes or the program and cannot be
    traced; the others may be (``HParams.env`` sweeps them in one program)."""

    num_robots: int = struct.field(pytree_node=False, default=3)
    """Robot slots N (static): the largest team an episode can hold."""
    min_team_size: int = struct.field(pytree_node=False, default=0)
    """Each ``reset`` draws the team size uniformly from ``[min_team_size, num_robots]`` and fills
    the first slots; 0 means always ``num_robots`` (static)."""
    arena_half_size: float = 1.0
    """The arena is ``[-h, h]^2`` (unless a density range is set); positions are clipped to it and
    the outward velocity zeroed."""
    density_min: float = 0.0
    """With ``density_max > 0``, each ``reset`` draws a density (robots per m^2) uniformly from
    ``[density_min, density_max]`` and sizes the square arena to hold the episode's team at it:
    ``h = sqrt(n / density) / 2``. 0 and 0: the fixed ``arena_half_size``."""
    density_max: float = 0.0
    """Upper end of the per-episode density range (0: no density range)."""
    mirror_fraction: float = 0.0
    """Share of the training scenes (``reset``) that are *mirror* scenes: the random starts, and
    each robot's goal its start reflected across the x axis, the y axis or a diagonal (one of the
    four, uniform), so that streams of robots meet head-on and cross in the middle as in
    ``one_sided`` and ``bilateral`` (our addition; 0: every scene ``random``). The goals keep the
    starts' pairwise distances and stay inside the square arena."""
    lane_fraction: float = 0.0
    """Share of the training scenes (``reset``) that are *lane* scenes: ``one_sided(n)`` or
    ``bilateral(n)`` (one of the two, uniform; ``one_sided`` for an odd team) at the episode's
    team size ``n``, in that scene's own arena (``scenarios.scenario_arena``), turned by a
    multiple of 90 degrees (uniform) and jittered by ``lane_jitter``: the layouts of the fixed
    evaluation scenes, so a policy trained with it is no longer held out from their layout, only
    from their draws (our addition; 0: no lane scene). Drawn after the mirror scene and replacing
    it."""
    lane_jitter: float = 0.05
    """Uniform noise (metres, per axis, on starts and goals) of a lane scene; at most
    ``(scenarios.LANE_SPACING - safe_distance) / 2`` so that the rows stay ``safe_distance``
    apart (0.05 at the defaults: the fixed evaluation scenes' jitter)."""
    dt: float = 0.1
    """Integration step in seconds (one front-end waypoint per step)."""
    damping: float = 0.25
    """Velocity damping per step, ``v' = (1 - damping) v + a dt``; in [0, 1)."""
    max_accel: float = 1.0
    """Acceleration scale: the action is clipped per axis to [-1, 1], then multiplied by this."""
    max_speed: float = 1.0
    """Speed cap applied to ``|v'|`` after the velocity update."""
    goal_radius: float = 0.1
    """A robot has reached its goal when ``|p - g| < goal_radius``."""
    safe_distance: float = 0.3
    """Two robots collide when their centres are closer than this (``r_safe`` of Eq. (11))."""
    r_th: float = 0.2
    """Safety-margin threshold of Eq. (13): penalized while ``0 <= |p_i - p_j| - safe < r_th``."""
    episode_length: int = struct.field(pytree_node=False, default=50)
    """Time limit in steps (static); reaching it is a truncation, not a termination."""
    obs_mode: Literal["relative", "paper"] = struct.field(pytree_node=False, default="relative")
    """``"relative"``: everything relative to the robot (own velocity, goal offset, distances to
    the four walls, the k nearest visible neighbours' relative positions and velocities), so the
    observation means the same in any arena and team; ``"paper"``: Eq. (11) as printed (index
    code, velocity, *absolute* position, goal offset, neighbours' relative positions)."""
    num_neighbors: int = struct.field(pytree_node=False, default=4)
    """k, the number of nearest other robots in each observation (static)."""
    sensing_radius: float = 1.0
    """A robot sees the other robots within this distance (centre to centre) and the walls within
    it (wall distances are clipped to it in ``relative`` mode); ``inf``: unlimited."""
    goal_obs_clip: float = 2.0
    """``relative`` mode: the goal offset is shortened to at most this length (metres), so goals
    farther than training ever placed them read as "far, in this direction"."""
    index_slots: int = struct.field(pytree_node=False, default=0)
    """Observe the robot index as a one-hot of ``i mod index_slots`` (0: not observed). The
    ``paper`` preset uses 3 (Eq. (11)'s index ``i``)."""
    observe_neighbor_velocity: bool = struct.field(pytree_node=False, default=True)
    """Add each neighbour's relative velocity to its observation slot (paper: positions only)."""
    observe_neighbor_gap: bool = struct.field(pytree_node=False, default=False)
    """Add each neighbour's gap ``|p_j - p_i| - safe_distance`` to its observation slot (the
    distance a network would otherwise have to compute from the relative position)."""
    observe_time_left: bool = struct.field(pytree_node=False, default=False)
    """Add the steps left in the episode to the observation, as ``min(episode_length - time,
    time_left_horizon) / time_left_horizon`` (1: at least the horizon left, 0: the last step
    taken; a rollout run past ``episode_length`` reads 0 from the limit on). With it the time
    limit is part of what a robot sees, so a learner may treat it as a true terminal
    (``TrainConfig.time_limit_terminal``; our addition, the paper observes no time)."""
    time_left_horizon: int = struct.field(pytree_node=False, default=50)
    """Steps at and beyond which ``observe_time_left`` reads 1 (static). Counted in steps, not
    as a share of the episode, so that "50 steps left" reads the same in an 80-step training
    episode and a 50-step evaluation one."""
    global_state_velocities: bool = struct.field(pytree_node=False, default=False)
    """Add all velocities to the critic's global state (paper, Eq. (12): positions and goals)."""
    goal_reward: float = 1.0
    """Eq. (13), case 1: reward while within ``goal_radius``."""
    collision_penalty: float = -0.35
    """Eq. (13), case 2: reward while colliding."""
    margin_penalty: float = -0.35
    """Eq. (13), case 3 offset: ``margin_penalty + margin_slope * d`` inside the safety margin."""
    margin_slope: float = 0.05
    """Eq. (13), case 3 slope on ``d`` = closest centre distance minus ``safe_distance``."""
    progress_scale: float = 1.0
    """Eq. (13), case 4: ``progress_scale * (d_goal(t-1) - d_goal(t))``."""
    margin_progress: float = 0.0
    """Weight of case 4's progress term inside the safety margin, in [0, 1]. 0 (paper, Eq. (13)'s
    cases): the margin term replaces the progress term, so entering the margin also forfeits the
    progress reward; 1: the margin term is added to it (with ``margin_slope * r_th =
    -margin_penalty`` the reward is then continuous at the margin's edge)."""
    timeout_penalty: float = 0.0
    """Added, on the step that reaches the time limit, to the reward of every active robot not
    within ``goal_radius`` (0: none, the paper's reward). With ``observe_time_left`` and
    ``TrainConfig.time_limit_terminal`` it makes arriving before the limit worth more than
    arriving just after it (our addition)."""
    goal_first: bool = struct.field(pytree_node=False, default=True)
    """Eq. (13)'s case order: the goal reward wins over the collision penalty (paper). ``False``
    puts the collision case first, so a robot parked on its goal still pays for being hit."""
    terminate_on_success: bool = struct.field(pytree_node=False, default=False)
    """End the episode (a true terminal) once every active robot is within ``goal_radius``.

    Off by default: with the paper's +1 per step at the goal, terminating would make finishing
    together worth less than hovering, so episodes end by the time limit only."""

    @property
    def team_range(self) -> tuple[int, int]:
        """``(smallest, largest)`` team size a ``reset`` draws."""
        return (self.min_team_size or self.num_robots, self.num_robots)


@struct.dataclass
class EnvState:
    pos: jax.Array  # [n_robots, 2] positions (inactive slots: parked, ignored)
    vel: jax.Array  # [n_robots, 2] velocities (inactive slots: zero)
    goal: jax.Array  # [n_robots, 2] goal positions
    active: jax.Array  # [n_robots] bool, the slots holding this episode's team
    arena: jax.Array  # [] float32, this episode's arena half-size h
    time: jax.Array  # [] int32, steps taken in this episode


def _slot_width(params: EnvParams) -> int:
    return 3 + 2 * params.observe_neighbor_velocity + params.observe_neighbor_gap


def obs_layout(params: EnvParams) -> dict[str, slice]:
    """Named column slices of one robot's observation.

    ``relative``: ``index`` (if observed), ``vel``, ``goal_rel``, ``walls`` (distances to the +x,
    -x, +y, -y walls), ``neighbors`` (k slots of [rel_pos(2), rel_vel(2) and gap(1) if observed,
    mask(1)]), ``time_left`` (if observed), ``r_safe``. ``paper``: ``index``, ``vel``, ``pos``,
    ``goal_rel``, ``neighbors``, ``time_left`` (if observed), ``r_safe``.
    """
    out, o = {}, 0

    def add(name: str, width: int) -> None:
        nonlocal o
        out[name] = slice(o, o + width)
        o += width

    add("index", params.index_slots)
    add("vel", 2)
    if params.obs_mode == "paper":
        add("pos", 2)
        add("goal_rel", 2)
    else:
        add("goal_rel", 2)
        add("walls", 4)
    add("neighbors", params.num_neighbors * _slot_width(params))
    if params.observe_time_left:
        add("time_left", 1)
    add("r_safe", 1)
    return out


def obs_dim(params: EnvParams) -> int:
    """Width of one robot's observation (``obs_layout``); independent of the team size."""
    return max(s.stop for s in obs_layout(params).values())


def _concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


def _is_int(value: Any) -> bool:
    return isinstance(value, int | np.integer) or (
        np.ndim(value) == 0 and np.issubdtype(np.asarray(value).dtype, np.integer)
    )


def placement_capacity(safe_distance: float) -> float:
    """Robots per m^2 that ``scenarios.random`` separates reliably: 40 % of the hexagonal packing
    density of discs of diameter ``safe_distance``."""
    return 0.4 * 0.9069 / (math.pi * (safe_distance / 2) ** 2)


def validate_params(params: EnvParams) -> None:
    """Raises ``ValueError`` naming the field of an out-of-range parameter (concrete ones only)."""
    if not isinstance(params, EnvParams):
        raise TypeError(f"params must be an envs.EnvParams, got {type(params).__name__}")

    def check(name: str, ok: Any, want: str) -> None:
        value = getattr(params, name)
        if not _concrete(value):
            return
        if not bool(np.all(ok(np.asarray(value)))):
            raise ValueError(f"EnvParams.{name} must be {want}, got {value!r}")

    for name in (
        "num_robots",
        "min_team_size",
        "num_neighbors",
        "index_slots",
        "episode_length",
        "time_left_horizon",
    ):
        if not _is_int(getattr(params, name)):
            raise TypeError(
                f"EnvParams.{name} must be an int, got {type(getattr(params, name)).__name__}"
            )
    check("num_robots", lambda v: v >= 1, ">= 1")
    check("num_neighbors", lambda v: v >= 0, ">= 0")
    check("index_slots", lambda v: v >= 0, ">= 0")
    check("episode_length", lambda v: v >= 1, ">= 1")
    check("time_left_horizon", lambda v: v >= 1, ">= 1")
    if not 0 <= params.min_team_size <= params.num_robots:
        raise ValueError(
            f"EnvParams.min_team_size must be in [0, num_robots={params.num_robots}] "
            f"(0: always num_robots), got {params.min_team_size}"
        )
    if params.obs_mode not in OBS_MODES:
        raise ValueError(f"EnvParams.obs_mode must be one of {OBS_MODES}, got {params.obs_mode!r}")
    for name in (
        "arena_half_size",
        "dt",
        "max_accel",
        "max_speed",
        "goal_radius",
        "safe_distance",
        "r_th",
    ):
        check(name, lambda v: np.isfinite(v) & (v > 0), "positive and finite")
    check("sensing_radius", lambda v: (v > 0) & ~np.isnan(v), "positive (inf: unlimited)")
    check("goal_obs_clip", lambda v: (v > 0) & ~np.isnan(v), "positive (inf: unclipped)")
    check("damping", lambda v: (v >= 0) & (v < 1), "in [0, 1)")
    for name in (
        "goal_reward",
        "collision_penalty",
        "margin_penalty",
        "margin_slope",
        "progress_scale",
        "timeout_penalty",
    ):
        check(name, np.isfinite, "finite")
    check("margin_progress", lambda v: (v >= 0) & (v <= 1), "in [0, 1]")
    check("mirror_fraction", lambda v: (v >= 0) & (v <= 1), "in [0, 1]")
    check("lane_fraction", lambda v: (v >= 0) & (v <= 1), "in [0, 1]")
    check("lane_jitter", lambda v: np.isfinite(v) & (v >= 0), ">= 0 and finite")
    lane = ("lane_fraction", "lane_jitter", "safe_distance")
    if all(_concrete(getattr(params, f)) for f in lane) and float(params.lane_fraction) > 0:
        most = (_scen.LANE_SPACING - float(params.safe_distance)) / 2
        if float(params.lane_jitter) > most + 1e-9:
            raise ValueError(
                f"EnvParams.lane_jitter must be in [0, {most:.3g}] (lane rows stand "
                f"{_scen.LANE_SPACING} m apart and robots safe_distance={params.safe_distance} "
                f"apart) when lane_fraction > 0, got {params.lane_jitter!r}"
            )
    for name in ("density_min", "density_max"):
        check(name, lambda v: np.isfinite(v) & (v >= 0), ">= 0 and finite")
    names = ("density_min", "density_max", "safe_distance", "arena_half_size")
    if not all(_concrete(getattr(params, f)) for f in names):
        return
    dmin, dmax = float(params.density_min), float(params.density_max)
    capacity = placement_capacity(float(params.safe_distance))
    if dmax > 0:
        if not 0 < dmin <= dmax:
            raise ValueError(
                f"EnvParams.density_min must be in (0, density_max={dmax}] when a density range "
                f"is set, got {dmin}"
            )
        if dmax > capacity:
            raise ValueError(
                f"EnvParams.density_max={dmax} robots/m^2 is too high to place robots "
                f"safe_distance={params.safe_distance} apart (at most {capacity:.2f} fit reliably)"
            )
    elif dmin > 0:
        raise ValueError(f"EnvParams.density_min={dmin} needs density_max > 0 (a density range)")
    else:
        side = 2 * float(params.arena_half_size)
        fits = int(capacity * side**2)
        if params.num_robots > fits:
            raise ValueError(
                f"EnvParams: arena_half_size={params.arena_half_size} is too small to place "
                f"num_robots={params.num_robots} robots safe_distance={params.safe_distance} apart "
                f"(at most {fits} fit reliably)"
            )


def validate_scene(starts: Any, goals: Any, params: EnvParams, arena: float | None = None) -> None:
    """Checks concrete starts/goals ``[n, 2]`` (n <= num_robots): finiteness, inside the arena
    (``arena`` or ``params.arena_half_size``, itself positive and finite), pairwise separation
    (``safe_distance``). A check whose arena or distance is traced is skipped."""
    h = params.arena_half_size if arena is None else arena
    if arena is not None and _concrete(arena):
        a = np.asarray(arena, np.float64)
        if a.shape != () or not (np.isfinite(a) and a > 0):
            raise ValueError(f"arena must be a positive finite half-size, got {arena!r}")
    if not _concrete(starts) or not _concrete(goals):
        return
    n_slots = params.num_robots
    s = np.asarray(starts, dtype=np.float64)
    g = np.asarray(goals, dtype=np.float64)
    if s.ndim != 2 or s.shape[-1] != 2 or not 1 <= s.shape[0] <= n_slots:
        raise ValueError(
            f"starts must have shape [n, 2] with 1 <= n <= num_robots={n_slots}, "
            f"got {list(s.shape)}"
        )
    if g.shape != s.shape:
        raise ValueError(
            f"goals must have the shape of starts {list(s.shape)}, got {list(g.shape)}"
        )
    h = float(h) if _concrete(h) else None
    sep = float(params.safe_distance) if _concrete(params.safe_distance) else None
    n = s.shape[0]
    for name, a in (("starts", s), ("goals", g)):
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(f"{name}[{int(np.argmax(bad))}] is not finite: {a[np.argmax(bad)]}")
        out = (np.abs(a) > h + 1e-9).any(axis=1) if h is not None else np.zeros(n, bool)
        if out.any():
            i = int(np.argmax(out))
            raise ValueError(f"{name}[{i}] = {a[i].tolist()} is outside the arena [-{h}, {h}]^2")
        if n > 1 and sep is not None:
            d = np.linalg.norm(a[:, None] - a[None], axis=-1)
            d[np.eye(n, dtype=bool)] = np.inf
            i, j = np.unravel_index(np.argmin(d), d.shape)
            if d[i, j] < sep:
                raise ValueError(
                    f"{name}[{i}] and {name}[{j}] are {d[i, j]:.3f} apart, closer than "
                    f"safe_distance={params.safe_distance}"
                )


def pairwise_distance(pos: jax.Array, active: jax.Array) -> jax.Array:
    """``[N, N]`` centre distances, ``inf`` on the diagonal and for any pair with an inactive
    slot."""
    n = pos.shape[0]
    diff = pos[:, None, :] - pos[None, :, :]
    d = jnp.sqrt(sq_length(diff) + jnp.eye(n))  # +eye keeps sqrt'(0) finite
    both = active[:, None] & active[None, :] & ~jnp.eye(n, dtype=bool)
    return jnp.where(both, d, jnp.inf)


EXCHANGE_MAX_OTHERS = 3
"""Up to this many others per robot, the k nearest are selected by compare-exchange steps on
per-component columns instead of ``lax.top_k`` and a gather (same slots, same order). Chosen by
``python -m experiments.bench_env --selection 3 4 5 6 --sizes 1 1024 --reps 4`` (``step_batch``
with each selection forced, side by side): at 1024 worlds 1.35x faster with 2 others, 1.17x with 3,
0.83x with 4 and 0.72x with 5 (its compare-exchanges grow quadratically with the others); at 1
world 0.96x, 0.87x, 0.79x and 0.66x, where a step costs microseconds either way."""


def _visible(d: jax.Array, params: EnvParams) -> jax.Array:
    """A neighbour at distance ``d`` is seen: within ``sensing_radius`` and finite (``inf`` marks
    an inactive slot or the robot itself, unseen even with an infinite radius)."""
    return jnp.isfinite(d) & (d <= params.sensing_radius)


def _nearest_by_exchange(state: EnvState, params: EnvParams, dist: jax.Array, kk: int) -> jax.Array:
    """``_neighbor_slots`` by a stable partial bubble sort: the others of robot i in index order
    as columns of ``[N]`` components (distance first), ``kk`` passes that each move the nearest
    remaining one forward, swapping only on a strictly smaller distance (so ties keep the lower
    index first, as ``lax.top_k``)."""
    n, k = params.num_robots, params.num_neighbors
    px, py, vx, vy = state.pos[:, 0], state.pos[:, 1], state.vel[:, 0], state.vel[:, 1]
    pair = [dist, px[None, :] - px[:, None], py[None, :] - py[:, None]]  # [N, N] each
    if params.observe_neighbor_velocity:
        pair += [vx[None, :] - vx[:, None], vy[None, :] - vy[:, None]]
    row = jnp.arange(n)
    cols = [[jnp.where(c < row, f[:, c], f[:, c + 1]) for f in pair] for c in range(n - 1)]
    for t in range(kk):
        for c in range(n - 2, t, -1):
            a, b = cols[c - 1], cols[c]
            swap = b[0] < a[0]
            cols[c - 1] = [jnp.where(swap, y, x) for x, y in zip(a, b, strict=True)]
            cols[c] = [jnp.where(swap, x, y) for x, y in zip(a, b, strict=True)]
    out = []
    for d, *fields in cols[:kk]:
        visible = _visible(d, params)
        if params.observe_neighbor_gap:
            fields.append(d - params.safe_distance)
        out += [jnp.where(visible, f, 0.0) for f in fields] + [visible.astype(jnp.float32)]
    out += [jnp.zeros((n,), jnp.float32)] * (_slot_width(params) * (k - kk))
    return jnp.stack(out, axis=-1)


class MultiRobotEnv:
    """Stateless N-slot world: ``reset(key, params)`` and the six-value ``step``.

    ``step`` auto-resets finished episodes (gymnax convention) and returns the last observation
    of the finished episode in ``info["final_obs"]``; ``step_env`` is the bare transition.
    """

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    @staticmethod
    def num_actions() -> int:
        return 2

    def obs_dim(self, params: EnvParams) -> int:
        return obs_dim(params)

    def global_state_dim(self, params: EnvParams) -> int:
        return params.num_robots * (6 if params.global_state_velocities else 4)

    # ------------------------------------------------------------------ reset
    def sample_scene(
        self, key: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, jax.Array, jax.Array, jax.Array]:
        """A scene of the training distribution: ``starts, goals [N, 2]``, the active mask
        ``[N]`` (the first ``n`` slots, ``n`` uniform in ``team_range``) and the arena ``h``; a
        ``random`` scene, with probability ``mirror_fraction`` its mirror scene, and with
        probability ``lane_fraction`` a lane scene in its own arena instead."""
        k_team, k_scene = jax.random.split(key)
        lo, hi = params.team_range
        n_slots = params.num_robots
        u = jax.random.uniform(k_team, (2,))
        n = lo + jnp.minimum(jnp.floor(u[0] * (hi - lo + 1)).astype(jnp.int32), hi - lo)
        density = params.density_min + u[1] * (params.density_max - params.density_min)
        h_density = jnp.sqrt(n.astype(jnp.float32) / jnp.maximum(density, 1e-6)) / 2
        h = jnp.where(params.density_max > 0, h_density, params.arena_half_size)
        h = h.astype(jnp.float32)
        active = jnp.arange(n_slots) < n
        starts, goals = _scen.random(k_scene, n_slots, h, params.safe_distance, active=active)
        # its own stream (fold_in): with mirror_fraction = 0 the scenes are the random ones
        u_m = jax.random.uniform(jax.random.fold_in(key, 1), (2,))
        reflect = jnp.asarray(MIRRORS)[jnp.minimum(jnp.floor(u_m[1] * 4).astype(jnp.int32), 3)]
        use = (u_m[0] < params.mirror_fraction) & active[:, None]
        goals = jnp.where(use, starts @ reflect.T, goals)
        # the lane scene on a third stream: with lane_fraction = 0 the scenes above are unchanged
        k_lane = jax.random.fold_in(key, 2)
        u_l = jax.random.uniform(k_lane, (3,))
        kind = (u_l[1] < 0.5).astype(jnp.int32)
        quarter = jnp.minimum(jnp.floor(u_l[2] * 4).astype(jnp.int32), 3)
        turn = jnp.asarray(ROTATIONS)[quarter]
        table_s, table_g, table_h = _scen.lane_tables(n_slots)
        ks, kg = jax.random.split(jax.random.fold_in(k_lane, 1))
        noise = lambda k: jax.random.uniform(
            k, (n_slots, 2), minval=-params.lane_jitter, maxval=params.lane_jitter
        )
        lane_s = jnp.asarray(table_s)[kind, n] @ turn.T + noise(ks)
        lane_g = jnp.asarray(table_g)[kind, n] @ turn.T + noise(kg)
        lane = (u_l[0] < params.lane_fraction) & active[:, None]
        starts = jnp.where(lane, lane_s, starts)
        goals = jnp.where(lane, lane_g, goals)
        h = jnp.where(u_l[0] < params.lane_fraction, jnp.asarray(table_h)[kind, n], h)
        return starts, goals, active, h

    def reset(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """A new scene of the training distribution (``sample_scene``), zero velocities."""
        validate_params(params)
        starts, goals, active, arena = self.sample_scene(key, params)
        return self.init_state(starts, goals, params, active, arena)

    def reset_to(
        self,
        starts: jax.Array,
        goals: jax.Array,
        params: EnvParams,
        arena: float | jax.Array | None = None,
    ) -> tuple[jax.Array, EnvState]:
        """Starts a given scene of ``n <= num_robots`` robots (``[n, 2]`` each) at zero velocity in
        the first ``n`` slots (the rest inactive), in the arena ``arena`` (default
        ``params.arena_half_size``). Validated when concrete."""
        validate_params(params)
        validate_scene(starts, goals, params, arena)
        starts = jnp.asarray(starts, jnp.float32)
        goals = jnp.asarray(goals, jnp.float32)
        n, pad = starts.shape[0], params.num_robots - starts.shape[0]
        starts = jnp.pad(starts, ((0, pad), (0, 0)))
        goals = jnp.pad(goals, ((0, pad), (0, 0)))
        active = jnp.arange(params.num_robots) < n
        return self.init_state(starts, goals, params, active, arena)

    def init_state(
        self,
        starts: jax.Array,
        goals: jax.Array,
        params: EnvParams,
        active: jax.Array | None = None,
        arena: float | jax.Array | None = None,
    ) -> tuple[jax.Array, EnvState]:
        """The state at rest on ``starts [N, 2]`` (no validation): ``(obs, state)``."""
        n = params.num_robots
        state = EnvState(
            pos=jnp.asarray(starts, jnp.float32),
            vel=jnp.zeros((n, 2), jnp.float32),
            goal=jnp.asarray(goals, jnp.float32),
            active=jnp.ones((n,), bool) if active is None else jnp.asarray(active, bool),
            arena=jnp.asarray(params.arena_half_size if arena is None else arena, jnp.float32),
            time=jnp.zeros((), jnp.int32),
        )
        return self.get_obs(state, params), state

    # ------------------------------------------------------------------ step
    def step_env(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One transition, no auto-reset: ``obs, state, reward, terminated, truncated, info``."""
        del key  # the world is deterministic given the action
        n = params.num_robots
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (n, 2):
            raise ValueError(
                f"action must have shape [num_robots={n}, 2], got {list(action.shape)}"
            )
        invalid = ~jnp.isfinite(action).all(axis=-1) & state.active  # [N]
        action = jnp.where(invalid[:, None] | ~state.active[:, None], 0.0, action)
        accel = jnp.clip(action, -1.0, 1.0) * params.max_accel
        vel = (1.0 - params.damping) * state.vel + accel * params.dt
        speed = jnp.sqrt(sq_length(vel))[:, None]
        vel = vel * jnp.minimum(1.0, params.max_speed / jnp.maximum(speed, 1e-12))
        pos = state.pos + vel * params.dt
        h = state.arena
        hit_wall = jnp.abs(pos) > h
        pos = jnp.clip(pos, -h, h)
        vel = jnp.where(hit_wall, 0.0, vel)
        new = state.replace(pos=pos, vel=vel, time=state.time + 1)

        dist = pairwise_distance(new.pos, new.active)  # [N, N], shared by reward and obs
        reward, info = self._reward(state, new, params, dist)
        info["invalid_action"] = invalid
        all_reached = (info["reached"] | ~state.active).all()
        terminated = all_reached if params.terminate_on_success else jnp.zeros((), bool)
        truncated = (new.time >= params.episode_length) & ~terminated
        return self._observe(new, params, dist), new, reward, terminated, truncated, info

    def step(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """``step_env`` then, where the episode ended, a fresh ``reset`` (gymnax auto-reset).

        The fresh scene is ``reset(k_reset, params)`` with ``k_reset = jax.random.split(key)[1]``,
        computed only when the episode has ended (``envs._ops.only_where``): under ``jax.vmap``
        it is drawn, for the whole batch, on the steps where some world finished and skipped on
        the others, so this per-world auto-reset costs about as much as ``step_batch``'s gated
        one. (The key is split inside the gate too: ``step_env`` ignores its key, so unfinished
        steps do no key hashing at all.)
        """
        k_step = jax.random.split(key)[0]
        obs, new, reward, terminated, truncated, info = self.step_env(k_step, state, action, params)
        done = terminated | truncated
        info["final_obs"] = obs
        info["final_state"] = new
        fresh = lambda key: self.reset(jax.random.split(key)[1], params)
        obs_re, state_re = only_where(done, fresh, key)
        state_out = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_re, new)
        obs_out = jnp.where(done, obs_re, obs)
        return obs_out, state_out, reward, terminated, truncated, info

    def reset_batch(
        self, key: jax.Array, params: EnvParams, num_envs: int
    ) -> tuple[jax.Array, EnvState]:
        """``num_envs`` independent resets: obs ``[B, N, obs_dim]``, state leaves ``[B, ...]``."""
        return jax.vmap(self.reset, (0, None))(jax.random.split(key, num_envs), params)

    def step_batch(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """``step`` over a batch of worlds (``action [B, N, 2]``) with one gated reset.

        Same results as ``vmap(step)`` in distribution, but the reset is drawn only when some world
        has finished (``lax.cond`` on the batch, not a per-world select), so worlds whose episodes
        end together, as with the default time limit, pay for one reset per episode, not per step.
        """
        k_step, k_reset = jax.random.split(key)
        b = action.shape[0]
        obs, new, reward, terminated, truncated, info = jax.vmap(self.step_env, (None, 0, 0, None))(
            k_step, state, action, params
        )
        done = terminated | truncated  # [B]
        info["final_obs"] = obs
        info["final_state"] = new

        def do_reset(operand):
            obs, new = operand
            obs_re, state_re = self.reset_batch(k_reset, params, b)
            sel = lambda a, c: jnp.where(done.reshape((b,) + (1,) * (a.ndim - 1)), a, c)
            return sel(obs_re, obs), jax.tree.map(sel, state_re, new)

        obs, new = jax.lax.cond(done.any(), do_reset, lambda operand: operand, (obs, new))
        return obs, new, reward, terminated, truncated, info

    def _reward(
        self, old: EnvState, new: EnvState, params: EnvParams, dist: jax.Array
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Eq. (13) per robot on the new state (``dist``: its ``pairwise_distance``), cases in the
        paper's order (collision first when ``goal_first`` is False); zero for inactive slots."""
        d_goal = jnp.sqrt(sq_length(new.pos - new.goal))
        d_goal_old = jnp.sqrt(sq_length(old.pos - old.goal))
        act = new.active
        reached = (d_goal < params.goal_radius) & act
        margin = dist.min(axis=1) - params.safe_distance  # [N], +inf without active neighbours
        collide = (margin < 0) & act
        near = (margin >= 0) & (margin < params.r_th)
        progress = params.progress_scale * (d_goal_old - d_goal)
        shaped = jnp.where(
            near,
            params.margin_penalty
            + params.margin_slope * jnp.where(near, margin, 0.0)
            + params.margin_progress * progress,
            progress,
        )
        if params.goal_first:
            reward = jnp.where(
                reached, params.goal_reward, jnp.where(collide, params.collision_penalty, shaped)
            )
        else:
            reward = jnp.where(
                collide, params.collision_penalty, jnp.where(reached, params.goal_reward, shaped)
            )
        timed_out = (new.time == params.episode_length) & ~reached
        reward = reward + jnp.where(timed_out, params.timeout_penalty, 0.0)
        reward = jnp.where(act, reward, 0.0)
        pair_collide = jnp.triu(dist < params.safe_distance, k=1)
        info = {
            "reached": reached,  # [N] active and within goal_radius now
            "collisions": collide,  # [N] closer than safe_distance to some active robot now
            "collision_pairs": pair_collide.sum().astype(jnp.int32),  # [] pairs in collision
            "min_distance": dist.min(),  # [] smallest pairwise distance (inf below two robots)
            "goal_distance": jnp.where(act, d_goal, 0.0),  # [N] (0 for inactive slots)
        }
        return reward.astype(jnp.float32), info

    # ------------------------------------------------------------------ views
    def get_obs(self, state: EnvState, params: EnvParams) -> jax.Array:
        """Eq. (11) for every slot: ``[N, obs_dim]`` (rows of inactive slots are zero).

        ``relative`` layout: index code (if ``index_slots``), own velocity, goal offset (length
        clipped to ``goal_obs_clip``), distances to the +x, -x, +y and -y walls (clipped to
        ``sensing_radius``), the k nearest *visible* other robots (active and within
        ``sensing_radius``, nearest first: relative position ``p_j - p_i``, relative velocity if
        enabled, a 1/0 mask; missing slots are zero), the steps left (if ``observe_time_left``),
        ``safe_distance``. ``paper`` layout: index code, own velocity, own absolute position, goal
        offset, the k neighbour slots, the steps left (if observed), ``safe_distance`` (see
        ``obs_layout``).
        """
        return self._observe(state, params, pairwise_distance(state.pos, state.active))

    def _observe(self, state: EnvState, params: EnvParams, dist: jax.Array) -> jax.Array:
        """``get_obs`` given the state's ``pairwise_distance`` ``dist [N, N]``."""
        n, k = params.num_robots, params.num_neighbors
        act = state.active
        parts = []
        if params.index_slots:
            parts.append(jax.nn.one_hot(jnp.arange(n) % params.index_slots, params.index_slots))
        goal_rel = state.goal - state.pos
        parts.append(state.vel)
        if params.obs_mode == "paper":
            parts += [state.pos, goal_rel]
        else:
            g = jnp.sqrt(sq_length(goal_rel))[:, None]
            parts.append(goal_rel * jnp.minimum(1.0, params.goal_obs_clip / jnp.maximum(g, 1e-9)))
            h = state.arena
            walls = jnp.stack(
                [
                    h - state.pos[:, 0],
                    h + state.pos[:, 0],
                    h - state.pos[:, 1],
                    h + state.pos[:, 1],
                ],
                axis=-1,
            )
            parts.append(jnp.minimum(walls, params.sensing_radius))
        if k:
            parts.append(self._neighbor_slots(state, params, dist))
        if params.observe_time_left:
            left = jnp.clip(params.episode_length - state.time, 0, params.time_left_horizon)
            parts.append(jnp.full((n, 1), left / params.time_left_horizon, jnp.float32))
        parts.append(jnp.full((n, 1), params.safe_distance, jnp.float32))
        obs = jnp.concatenate([p.astype(jnp.float32) for p in parts], axis=-1)
        return jnp.where(act[:, None], obs, 0.0)

    def _neighbor_slots(self, state: EnvState, params: EnvParams, dist: jax.Array) -> jax.Array:
        """``[N, k * width]``: the k nearest visible others of every slot, nearest first (ties: the
        lower index first, as ``lax.top_k``), from the state's ``pairwise_distance`` ``dist``."""
        n, k = params.num_robots, params.num_neighbors
        width = _slot_width(params)
        kk = min(k, n - 1)
        if kk <= 0:
            return jnp.zeros((n, k * width), jnp.float32)
        dist = jnp.where(jnp.isnan(dist), jnp.inf, dist)  # a NaN robot is never seen, or ranked
        if n - 1 <= EXCHANGE_MAX_OTHERS:
            return _nearest_by_exchange(state, params, dist, kk)
        neg, nbr = jax.lax.top_k(-dist, kk)  # [N, kk] nearest first
        visible = _visible(-neg, params)[..., None]
        fields = [state.pos[nbr] - state.pos[:, None, :]]
        if params.observe_neighbor_velocity:
            fields.append(state.vel[nbr] - state.vel[:, None, :])
        if params.observe_neighbor_gap:
            fields.append(-neg[..., None] - params.safe_distance)
        # a select, not a product: a slot picked for want of visible robots may be an inactive
        # one, and those may hold any value (inf * 0 is nan)
        slot = jnp.where(visible, jnp.concatenate(fields, axis=-1), 0.0)
        slot = jnp.concatenate([slot, visible.astype(slot.dtype)], axis=-1)
        return jnp.pad(slot, ((0, 0), (0, k - kk), (0, 0))).reshape(n, -1)

    def global_state(self, state: EnvState, params: EnvParams) -> jax.Array:
        """Eq. (12): all positions then all goals (then velocities if enabled), flat ``[N*4]``;
        inactive slots are zero."""
        m = state.active[:, None]
        parts = [
            jnp.where(m, state.pos, 0.0).reshape(-1),
            jnp.where(m, state.goal, 0.0).reshape(-1),
        ]
        if params.global_state_velocities:
            parts.append(jnp.where(m, state.vel, 0.0).reshape(-1))
        return jnp.concatenate(parts)
