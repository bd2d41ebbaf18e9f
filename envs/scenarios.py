"""Scenarios: pure functions of a key returning ``(starts, goals)``, each ``[n_robots, 2]``.

``random`` is the paper's training and evaluation distribution; ``crossing`` is its 3-robot fully
interactive scene (Fig. 6); ``one_sided`` and ``bilateral`` are the generalization scenes of Fig. 7
(6 and 12 robots there), defined here for any team size with an arena that grows at a documented
density (``scenario_arena``); ``circle_swap`` is the classical antipodal swap. The paper gives no
coordinates for its fixed scenes; the ones here are chosen so that straight-line paths cross, and
are documented on each function. Every function accepts a key (ignored unless the scene is random
or jittered) so the set is uniform.
"""

from __future__ import annotations

import functools
import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs._ops import only_where, sq_length

__all__ = [
    "SCENARIOS",
    "bilateral",
    "circle_swap",
    "crossing",
    "get",
    "lane_tables",
    "one_sided",
    "density_arena",
    "random",
    "scenario_arena",
]

SEPARATION_SLACK = 1e-5
"""Relative margin by which ``random`` keeps points farther apart than asked, so that the
separation also holds when the float32 positions are measured in float64."""

FIRST_ROUNDS = 4
"""Rounds of ``random``'s parallel rejection whose candidates come from one draw up front (one
draw is much cheaper than several); each later round draws its own, and runs only while some
point is still too close."""


def _too_close(pts: jax.Array, active: jax.Array, min_sep: jax.Array) -> jax.Array:
    """``[..., N]`` bool: active point i of ``pts [..., N, 2]`` is closer than ``min_sep`` to an
    active point of lower index."""
    n = pts.shape[-2]
    d2 = sq_length(pts[..., :, None, :] - pts[..., None, :, :])
    lower = np.tril(np.ones((n, n), bool), -1)
    close = (d2 < (min_sep * (1 + SEPARATION_SLACK)) ** 2) & lower & active[None, :]
    return close.any(axis=-1) & active


def _grid_fallback(
    u: jax.Array, active: jax.Array, half: jax.Array, min_sep: jax.Array
) -> jax.Array:
    """``[N, 2]`` points on distinct cells of a square grid of cells at least ``min_sep`` wide:
    the active ones are pairwise separated whenever the grid has a cell for each (the capacity
    ``validate_params`` enforces guarantees it). The cells are consecutive (row-major, from a
    random first cell), assigned to the robots in random order, each point jittered within its
    cell's slack. ``u [3 N + 1]``: uniform numbers in [0, 1) for the order, the first cell and
    the jitter."""
    num = active.shape[0]
    sep = min_sep * (1 + 2 * SEPARATION_SLACK)
    m = jnp.maximum(jnp.floor(2 * half / sep), 1.0).astype(jnp.int32)  # cells per side
    cell = 2 * half / m
    # each robot's place in a random order of the active ones (ties to the lower index), so the
    # active robots take ranks 0, 1, ... and distinct cells
    order = jnp.where(active, u[:num], 2.0)
    lower = np.arange(num)[None, :] < np.arange(num)[:, None]
    rank = ((order[None, :] < order[:, None]) | ((order[None, :] == order[:, None]) & lower)).sum(1)
    first = jnp.floor(u[num] * (m * m).astype(jnp.float32)).astype(jnp.int32)
    idx = (first + rank) % (m * m)
    centre = -half + cell * (jnp.stack([idx % m, idx // m], axis=-1) + 0.5)
    slack = jnp.maximum(cell - sep, 0.0) / 2
    return centre + (2 * u[num + 1 :].reshape(num, 2) - 1) * slack


def _place_apart(
    key: jax.Array,
    sets: int,
    active: jax.Array,
    half: jax.Array,
    min_sep: jax.Array,
    max_tries: int,
) -> jax.Array:
    """``[sets, N, 2]``: independent sets of points uniform in ``[-half, half]^2``, the
    ``active`` ones of each set pairwise at least ``min_sep`` apart (inactive ones are drawn but
    unconstrained).

    Parallel rejection: every point is drawn at once; each round then redraws, uniformly and all
    together, every active point closer than ``min_sep`` to an active point of lower index. So
    point 0 is uniform and each later one uniform over the area clear of the points before it, as
    in sequential placement. The first ``FIRST_ROUNDS`` rounds' candidates come from one draw;
    later rounds run in a ``lax.while_loop`` only while some point is too close. If ``max_tries``
    draws per point leave a conflict (not seen at the densities ``validate_params`` accepts), that
    set is placed by ``_grid_fallback`` instead, which separates it whenever the grid holds it.
    """
    num = active.shape[0]
    k_once, k_rounds = jax.random.split(key)
    first = min(FIRST_ROUNDS, max_tries)
    # One flat draw (far faster to run and to compile than several, or than a many-axis one,
    # under vmap on CPU) for the first rounds' candidates and the grid fallback's numbers.
    n_cand, n_grid = first * sets * num * 2, sets * (3 * num + 1)
    u = jax.random.uniform(k_once, (n_cand + n_grid,))
    cand = ((2 * u[:n_cand] - 1) * half).reshape(first, sets, num, 2)
    grid_u = u[n_cand:].reshape(sets, 3 * num + 1)

    def draw(k: jax.Array) -> jax.Array:
        u = jax.random.uniform(k, (sets * num * 2,), minval=-half, maxval=half)
        return u.reshape(sets, num, 2)

    pts = cand[0]
    bad = _too_close(pts, active, min_sep)  # [sets, N]
    for r in range(1, first):
        pts = jnp.where(bad[..., None], cand[r], pts)
        bad = _too_close(pts, active, min_sep)

    def redraw(carry):
        i, pts, bad = carry
        pts = jnp.where(bad[..., None], draw(jax.random.fold_in(k_rounds, i)), pts)
        return i + 1, pts, _too_close(pts, active, min_sep)

    _, pts, bad = jax.lax.while_loop(
        lambda carry: carry[2].any() & (carry[0] < max_tries),
        redraw,
        (jnp.int32(first), pts, bad),
    )
    failed = bad.any(axis=-1)  # [sets]
    grid_sets = jax.vmap(_grid_fallback, (0, None, None, None))
    grid = only_where(failed.any(), lambda g: grid_sets(g, active, half, min_sep), grid_u)
    return jnp.where(failed[:, None, None], grid, pts)


def random(
    key: jax.Array,
    num_robots: int = 3,
    arena_half_size: float = 1.0,
    min_separation: float = 0.3,
    max_tries: int | None = None,
    *,
    active: jax.Array | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Starts and goals uniform in the arena; starts pairwise >= ``min_separation``, goals too.

    Placed by parallel rejection (``_place_apart``): at most ``max_tries`` draws per robot
    (default ``64 + 8 * num_robots``), then a grid placement that still separates them. Reliable
    at every density ``EnvParams`` validation accepts (``placement_capacity``); a team that does
    not fit the arena at all gets some pairs closer. ``active`` (``[num_robots]`` bool, default
    all): only these robots are separated, the others are drawn but unconstrained (padded slots).
    ``arena_half_size`` and ``min_separation`` may be traced; ``num_robots`` and ``max_tries`` are
    static.
    """
    if not isinstance(num_robots, int | np.integer) or num_robots < 1:
        raise ValueError(f"random: num_robots must be an int >= 1, got {num_robots!r}")
    if max_tries is None:
        max_tries = 64 + 8 * num_robots
    if not isinstance(max_tries, int | np.integer) or max_tries < 1:
        raise ValueError(f"random: max_tries must be an int >= 1, got {max_tries!r}")
    if active is None:
        active = jnp.ones((num_robots,), bool)
    active = jnp.asarray(active, bool)
    if active.shape != (num_robots,):
        raise ValueError(
            f"random: active must have shape [num_robots={num_robots}], got {list(active.shape)}"
        )
    half = jnp.asarray(arena_half_size, jnp.float32)
    sep = jnp.asarray(min_separation, jnp.float32)
    starts, goals = _place_apart(key, 2, active, half, sep, int(max_tries))
    return starts, goals


def _jittered(
    key: jax.Array | None, starts: jax.Array, goals: jax.Array, jitter: float
) -> tuple[jax.Array, jax.Array]:
    """Adds independent uniform noise in ``[-jitter, jitter]`` to starts and goals (if asked)."""
    if key is None or not jitter:
        return starts, goals
    ks, kg = jax.random.split(key)
    noise = lambda k, x: x + jax.random.uniform(k, x.shape, minval=-jitter, maxval=jitter)
    return noise(ks, starts), noise(kg, goals)


def crossing(key: jax.Array | None = None, jitter: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """The 3-robot fully interactive scene: three straight paths that all cross at the centre.

    Robot 0 goes lower-left to upper-right, robot 1 lower-right to upper-left, robot 2 top to
    bottom; straight at full speed they would all meet at the origin at about the same time.
    ``jitter`` adds uniform noise (in metres) to starts and goals.
    """
    starts = jnp.array([[-0.7, -0.5], [0.7, -0.5], [0.0, 0.75]])
    goals = jnp.array([[0.7, 0.5], [-0.7, 0.5], [0.0, -0.75]])
    return _jittered(key, starts, goals, jitter)


ONE_SIDED_DENSITY = 1.5
"""Robots per m^2 of ``one_sided``'s arena (6 robots: the 2 m arena of the training scenes)."""
BILATERAL_DENSITY = 2.0
"""Robots per m^2 of ``bilateral``'s arena: denser than ``one_sided`` (the paper's 12-robot scene
is "a smaller scenario scale to increase the difficulty")."""
LANE_SPACING = 0.4
"""Metres between the rows of ``one_sided`` and ``bilateral`` (and between ``one_sided``'s
columns); above ``safe_distance`` with room for jitter."""
CIRCLE_SPACING = 0.45
"""Metres between neighbours of a large ``circle_swap`` (straight line); 0.8 m radius circles of
up to 11 robots are at least this sparse."""
WALL_MARGIN = 0.2
"""Metres kept between a fixed scene's outermost robots and the walls."""
JITTER_TOLERANCE = 0.05
"""Largest ``jitter`` (metres, per axis) under which every fixed scene keeps its robots pairwise
at least 0.3 m (the default ``safe_distance``) apart and inside its arena: grid neighbours stand
``LANE_SPACING`` apart along an axis (0.4 - 2 * 0.05 = 0.3), circle neighbours ``CIRCLE_SPACING``
apart in any direction (0.45 - 2 * sqrt(2) * 0.05 > 0.3)."""


def density_arena(num_robots: int, density: float, minimum: float = 1.0) -> float:
    """Half-size of the square arena holding ``num_robots`` at ``density`` robots per m^2 (at
    least ``minimum``)."""
    return max(minimum, math.sqrt(num_robots / density) / 2)


def _grid(num: int, half: float, cols_x: np.ndarray, rows: int) -> np.ndarray:
    """``num`` points on ``len(cols_x)`` columns of ``rows`` rows spaced ``LANE_SPACING``,
    centred in y, filled column by column (column order as given)."""
    ys = (np.arange(rows) - (rows - 1) / 2) * LANE_SPACING
    pts = [[float(x), float(y)] for x in cols_x for y in ys]
    return np.asarray(pts[:num])


def _max_rows(half: float) -> int:
    return int(math.floor((2 * half - 2 * WALL_MARGIN) / LANE_SPACING + 1e-9)) + 1


def one_sided(
    key: jax.Array | None = None, num_robots: int = 6, jitter: float = 0.0
) -> tuple[jax.Array, jax.Array]:
    """All robots start in columns on the left and cross to the right side, to the start grid
    mirrored in reverse order, so most pairs of straight paths cross (every pair up to 4 robots,
    12 of the 15 pairs for 6: the paper's "all robots interact fully from the same side to the
    other side").

    The arena grows with the team at ``ONE_SIDED_DENSITY`` (``scenario_arena``): half-size
    ``max(1, sqrt(n / 1.5) / 2)``, i.e. 1.0 m up to 6 robots, 1.41 m for 12, 2.0 m for 24. Rows
    are ``LANE_SPACING`` apart; a column holds as many rows as fit ``WALL_MARGIN`` inside the
    walls, and further columns stand ``LANE_SPACING`` closer to the centre. ``n = 6``: two
    columns (``x = -0.8, -0.4``) of three rows.
    """
    half = density_arena(num_robots, ONE_SIDED_DENSITY)
    rows = min(_max_rows(half), num_robots)
    cols = math.ceil(num_robots / rows)
    rows = math.ceil(num_robots / cols)  # balance the columns
    x0 = half - WALL_MARGIN
    xs = -x0 + LANE_SPACING * np.arange(cols)
    left = _grid(num_robots, half, xs, rows)
    starts = jnp.asarray(left)
    goals = jnp.asarray(left[::-1] * np.array([-1.0, 1.0]))
    return _jittered(key, starts, goals, jitter)


def bilateral(
    key: jax.Array | None = None, num_robots: int = 12, jitter: float = 0.0
) -> tuple[jax.Array, jax.Array]:
    """Two groups cross in opposite directions, lane by lane: half the robots stand in columns on
    the left, half mirrored on the right, and every robot's goal is its mirror image in x, so each
    lane holds head-on pairs.

    The arena grows with the team at ``BILATERAL_DENSITY`` (``scenario_arena``): half-size
    ``max(1, sqrt(n / 2) / 2)``, i.e. 1.0 m up to 8 robots, 1.22 m for 12, 1.73 m for 24. Each
    side has two columns (``x = +-(h - 0.2)`` and ``LANE_SPACING`` further in), more when the rows
    do not fit. Needs an even ``num_robots`` >= 2.
    """
    if num_robots < 2 or num_robots % 2:
        raise ValueError(f"bilateral: num_robots must be even and >= 2, got {num_robots}")
    half = density_arena(num_robots, BILATERAL_DENSITY)
    per_side = num_robots // 2
    cols = max(min(2, per_side), math.ceil(per_side / _max_rows(half)))
    rows = math.ceil(per_side / cols)
    xs = -(half - WALL_MARGIN) + LANE_SPACING * np.arange(cols)
    left = _grid(per_side, half, xs, rows)
    right = left * np.array([-1.0, 1.0])
    starts = jnp.asarray(np.concatenate([left, right], axis=0))
    goals = starts * jnp.array([-1.0, 1.0])
    return _jittered(key, starts, goals, jitter)


def circle_swap(
    key: jax.Array | None = None,
    num_robots: int = 4,
    radius: float | None = None,
    jitter: float = 0.0,
) -> tuple[jax.Array, jax.Array]:
    """Robots evenly spaced on a circle swap to the antipodal point (symmetric at 0 jitter).

    Default radius: 0.8 m, or larger for big teams (12 and more) so that neighbours stand
    ``CIRCLE_SPACING`` apart (the arena grows with it, ``scenario_arena``).
    """
    r = _circle_radius(num_robots) if radius is None else radius
    ang = 2 * jnp.pi * jnp.arange(num_robots) / num_robots
    starts = r * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=1)
    goals = -starts
    return _jittered(key, starts, goals, jitter)


def _circle_radius(num_robots: int) -> float:
    if num_robots < 2:
        return 0.8
    return max(0.8, CIRCLE_SPACING / (2 * math.sin(math.pi / num_robots)))


SCENARIOS: dict[str, Callable[..., tuple[jax.Array, jax.Array]]] = {
    "random": random,
    "crossing": crossing,
    "one_sided": one_sided,
    "bilateral": bilateral,
    "circle_swap": circle_swap,
}

# Team size each scene is designed for.
_DEFAULT_SIZE: dict[str, int] = {
    "random": 3,
    "crossing": 3,
    "one_sided": 6,
    "bilateral": 12,
    "circle_swap": 4,
}


def get(name: str) -> Callable[..., tuple[jax.Array, jax.Array]]:
    """Looks up a scenario by name; an unknown name lists the valid ones."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid: {sorted(SCENARIOS)}")
    return SCENARIOS[name]


def scenario_arena(name: str, num_robots: int | None = None) -> tuple[int, float]:
    """``(num_robots, arena_half_size)`` of a scenario (``num_robots`` default: the size the
    scene is designed for). ``random`` and ``crossing`` use the 2 m arena."""
    get(name)
    n = _DEFAULT_SIZE[name] if num_robots is None else int(num_robots)
    if name == "crossing" and n != 3:
        raise ValueError(f"crossing is a 3-robot scene, got num_robots={n}")
    if name == "one_sided":
        return n, density_arena(n, ONE_SIDED_DENSITY)
    if name == "bilateral":
        return n, density_arena(n, BILATERAL_DENSITY)
    if name == "circle_swap":
        return n, max(1.0, _circle_radius(n) + WALL_MARGIN)
    return n, 1.0


@functools.lru_cache(maxsize=8)
def lane_tables(num_slots: int) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
    """The lane scenes of every team size up to ``num_slots``, padded, for training
    (``EnvParams.lane_fraction``): ``starts, goals [2, num_slots + 1, num_slots, 2]`` and the
    arena half-sizes ``[2, num_slots + 1]``, indexed ``[kind, n]`` with kind 0 ``one_sided(n)``
    and kind 1 ``bilateral(n)`` (``one_sided(n)`` again for an odd ``n``, which ``bilateral``
    does not take). Unused slots are zero; ``n = 0`` is all zero in a 1 m arena."""
    if not isinstance(num_slots, int | np.integer) or num_slots < 1:
        raise ValueError(f"lane_tables: num_slots must be an int >= 1, got {num_slots!r}")
    starts = np.zeros((2, num_slots + 1, num_slots, 2), np.float32)
    goals = np.zeros_like(starts)
    half = np.ones((2, num_slots + 1), np.float32)
    for n in range(1, num_slots + 1):
        for kind in (0, 1):
            name = "bilateral" if kind and n % 2 == 0 else "one_sided"
            with jax.ensure_compile_time_eval():  # concrete even when called under a trace
                s, g = (np.asarray(x) for x in SCENARIOS[name](None, n))
            starts[kind, n, :n], goals[kind, n, :n] = s, g
            half[kind, n] = scenario_arena(name, n)[1]
    return starts, goals, half
