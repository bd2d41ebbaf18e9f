"""Tests of the multi-robot world (``envs``): API, dynamics, reward, observation, padded slots,
scenes, auto-reset, input.

The dynamics, the reward (Eq. (13)), both observation readings (Eq. (11)) and the global state
(Eq. (12)) are checked step by step against the plain NumPy reference below, written from the
specification (``envs`` docstrings) and sharing no code with ``envs``.
"""

from __future__ import annotations

import collections
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import EnvParams, EnvState, MultiRobotEnv, obs_dim, obs_layout, scenarios
from envs._ops import only_where
from envs.world import placement_capacity

ENV = MultiRobotEnv()
KEY = jax.random.key(0)
CAP = placement_capacity(0.3)  # robots per m^2 that validate_params lets a reset place
NKEYS = 500  # scenes per batched draw: every batched reset and scene draw uses this many keys,
KEYS = jax.random.split(KEY, NKEYS)  # so that each team size compiles once

B = 6  # the batch size of the batched step tests (one compile each)
P_PADDED = EnvParams(
    num_robots=5, min_team_size=2, density_min=1.0, density_max=3.0, episode_length=20
)
"""Five slots, teams of 2 to 5, per-episode arenas at 1-3 robots/m^2: most tests step this world,
changing only traced fields, so that they share its compiled programs."""

# Module-level jitted entry points: params travel as an argument, so one compile serves every
# configuration with the same static fields and shapes. Each counts its traces (a Python side
# effect runs only while tracing) for the compile-count guard.
TRACES: collections.Counter = collections.Counter()


def _counted(name, fn):
    def traced(*args):
        TRACES[name] += 1
        return fn(*args)

    return jax.jit(traced)


J_STEP = _counted("step", ENV.step)
J_STEP_ENV = _counted("step_env", ENV.step_env)
J_RESET = _counted("reset", ENV.reset)
J_STEP_BATCH = _counted("step_batch", ENV.step_batch)
J_VSTEP = _counted("vmap_step", jax.vmap(ENV.step, (0, 0, 0, None)))
J_VSTEP_ENV = jax.jit(jax.vmap(ENV.step_env, (None, 0, 0, None)))
J_VRESET = jax.jit(jax.vmap(ENV.reset, (0, None)))
J_OBS = jax.jit(ENV.get_obs)
J_GLOBAL = jax.jit(ENV.global_state)
J_VIEWS = jax.jit(jax.vmap(lambda s, p: (ENV.get_obs(s, p), ENV.global_state(s, p)), (0, None)))
# scenarios.random over a batch of keys: one compile per team size and max_tries, the arena and
# the spacing traced
J_RANDOM = jax.jit(
    lambda keys, n, h, s, t, a: jax.vmap(lambda k: scenarios.random(k, n, h, s, t, active=a))(keys),
    static_argnums=(1, 4),
)


def random_scenes(n, half, sep=0.3, max_tries=None, active=None):
    """``NKEYS`` scenes ``scenarios.random(KEYS[i], n, half, sep, max_tries, active=...)``."""
    a = np.ones(n, bool) if active is None else np.asarray(active, bool)
    return J_RANDOM(KEYS, n, half, sep, max_tries, jnp.asarray(a))


def reset_batch(key, params, num):
    """``ENV.reset_batch(key, params, num)`` by its definition: ``reset`` of each split key
    (one compiled ``reset`` for every batch size)."""
    out = [J_RESET(k, params) for k in jax.random.split(key, num)]
    return jax.tree.map(lambda *x: jnp.stack(x), *out)


def make_state(pos, goal, vel=None, time=0, active=None, arena=1.0) -> EnvState:
    pos = jnp.asarray(pos, jnp.float32)
    n = pos.shape[0]
    return EnvState(
        pos=pos,
        vel=jnp.zeros_like(pos) if vel is None else jnp.asarray(vel, jnp.float32),
        goal=jnp.asarray(goal, jnp.float32),
        active=jnp.ones(n, bool) if active is None else jnp.asarray(active, bool),
        arena=jnp.asarray(arena, jnp.float32),
        time=jnp.asarray(time, jnp.int32),
    )


def min_pair_distance(x, active=None) -> np.ndarray:
    """Smallest pairwise distance of ``x [..., n, 2]`` over the active points (inf below two)."""
    x = np.asarray(x, np.float64)
    n = x.shape[-2]
    d = np.linalg.norm(x[..., :, None, :] - x[..., None, :, :], axis=-1)
    off = ~np.eye(n, dtype=bool)
    if active is not None:
        a = np.asarray(active, bool)
        off = off & a[..., :, None] & a[..., None, :]
    return np.where(off, d, np.inf).min(axis=(-1, -2))


def smallest_accepted_half(n: int, sep: float = 0.3) -> float:
    """The smallest fixed arena half-size in which ``validate_params`` accepts ``n`` robots."""
    h = math.sqrt(n / placement_capacity(sep)) / 2
    while int(placement_capacity(sep) * (2 * h) ** 2) < n:
        h *= 1.0001
    return h


def assert_trees_equal(a, b, atol=0.0):
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_allclose(np.asarray(x), np.asarray(y), atol=atol, rtol=0)


# ------------------------------------------------------------------ NumPy reference
# Cases of Eq. (13), in the paper's order; -1 for an inactive slot.
GOAL, COLLISION, MARGIN, PROGRESS = range(4)
TOL = 1e-5  # float32 vs float64: quantities this close to a threshold are not compared


def ref_step(pos, vel, goal, action, active, arena, p: EnvParams) -> dict:
    """One transition of the specified world, in float64 and plain Python/NumPy. Inactive slots
    take no part: no action, no reward (0), never reached, never in collision, never a
    neighbour; their own new position and velocity are left unspecified (``nan`` here)."""
    pos, vel, goal, action = (np.array(x, np.float64) for x in (pos, vel, goal, action))
    active = np.asarray(active, bool)
    h = float(arena)
    n = pos.shape[0]
    invalid = np.array([active[i] and not np.all(np.isfinite(action[i])) for i in range(n)])
    new_p = np.full_like(pos, np.nan)
    new_v = np.full_like(pos, np.nan)
    unclipped = np.zeros_like(pos)
    speed_capped = np.zeros(n, bool)
    wall = np.zeros((n, 2), bool)
    for i in np.flatnonzero(active):
        a = np.zeros(2) if invalid[i] else np.clip(action[i], -1.0, 1.0) * p.max_accel
        v = (1.0 - p.damping) * vel[i] + a * p.dt
        s = math.hypot(v[0], v[1])
        if s > p.max_speed:
            v = v * (p.max_speed / s)
            speed_capped[i] = True
        x = pos[i] + v * p.dt
        unclipped[i] = x
        for ax in range(2):
            if abs(x[ax]) > h:
                x[ax] = math.copysign(h, x[ax])
                v[ax] = 0.0
                wall[i, ax] = True
        new_p[i], new_v[i] = x, v

    reward = np.zeros(n)
    case = np.full(n, -1)
    ambiguous = np.zeros(n, bool)
    margin = np.full(n, np.inf)
    d_goal = np.zeros(n)
    pairs, ambiguous_pairs, closest = 0, False, math.inf
    for i in np.flatnonzero(active):
        d_goal[i] = math.dist(new_p[i], goal[i])
        others = [math.dist(new_p[i], new_p[j]) for j in np.flatnonzero(active) if j != i]
        for j in np.flatnonzero(active):
            if j > i:
                dij = math.dist(new_p[i], new_p[j])
                pairs += dij < p.safe_distance
                ambiguous_pairs |= abs(dij - p.safe_distance) < TOL
                closest = min(closest, dij)
        d = min(others) - p.safe_distance if others else math.inf
        margin[i] = d
        progress = math.dist(pos[i], goal[i]) - d_goal[i]
        at_goal, hit = d_goal[i] < p.goal_radius, d < 0
        if at_goal and (p.goal_first or not hit):
            case[i], reward[i] = GOAL, p.goal_reward
        elif hit:
            case[i], reward[i] = COLLISION, p.collision_penalty
        elif 0 <= d < p.r_th:
            case[i] = MARGIN
            reward[i] = p.margin_penalty + p.margin_slope * d
            reward[i] += p.margin_progress * p.progress_scale * progress
        else:
            case[i], reward[i] = PROGRESS, p.progress_scale * progress
        ambiguous[i] = abs(d_goal[i] - p.goal_radius) < TOL or abs(d) < TOL or abs(d - p.r_th) < TOL
    wall_ambiguous = (np.abs(np.abs(unclipped) - h) < TOL).any(axis=1)
    return {
        "pos": new_p,
        "vel": new_v,
        "reward": reward,
        "case": case,
        "ambiguous": ambiguous,
        "wall_ambiguous": wall_ambiguous,
        "wall": wall.any(axis=1),
        "speed_capped": speed_capped,
        "reached": active & (d_goal < p.goal_radius),
        "collisions": margin < 0,
        "collision_pairs": pairs,
        "ambiguous_pairs": ambiguous_pairs,
        "min_distance": closest,
        "goal_distance": d_goal,
        "invalid": invalid,
    }


def ref_obs(pos, vel, goal, active, arena, p: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (11) per slot (zero rows for inactive slots) and a per-slot flag: True where a
    distance tie or a distance at the sensing radius makes the neighbour slots moot."""
    pos, vel, goal = (np.array(x, np.float64) for x in (pos, vel, goal))
    active = np.asarray(active, bool)
    h, r = float(arena), p.sensing_radius
    n, k = pos.shape[0], p.num_neighbors
    width = 5 if p.observe_neighbor_velocity else 3
    d_obs = p.index_slots + (6 if p.obs_mode == "paper" else 8) + k * width + 1
    rows, tie = np.zeros((n, d_obs)), np.zeros(n, bool)
    for i in np.flatnonzero(active):
        row = []
        if p.index_slots:
            code = [0.0] * p.index_slots
            code[i % p.index_slots] = 1.0
            row += code
        row += [*vel[i]]
        g = goal[i] - pos[i]
        if p.obs_mode == "paper":
            row += [*pos[i], *g]
        else:
            length = math.hypot(*g)
            if length > p.goal_obs_clip:
                g = g * (p.goal_obs_clip / length)
            row += [*g]
            x, y = pos[i]
            row += [min(h - x, r), min(h + x, r), min(h - y, r), min(h + y, r)]
        others = sorted((math.dist(pos[i], pos[j]), j) for j in np.flatnonzero(active) if j != i)
        ds = [d for d, _ in others[: k + 1]]
        tie[i] = any(b - a < TOL for a, b in zip(ds, ds[1:], strict=False)) or any(
            abs(d - r) < TOL for d in ds
        )
        for s in range(k):
            if s < len(others) and others[s][0] <= r:
                j = others[s][1]
                row += [*(pos[j] - pos[i])]
                if p.observe_neighbor_velocity:
                    row += [*(vel[j] - vel[i])]
                row += [1.0]
            else:
                row += [0.0] * width
        row.append(p.safe_distance)
        rows[i] = row
    return rows, tie


def ref_global_state(pos, vel, goal, active, p: EnvParams) -> np.ndarray:
    m = np.asarray(active, bool)[:, None]
    parts = [np.where(m, pos, 0.0).ravel(), np.where(m, goal, 0.0).ravel()]
    if p.global_state_velocities:
        parts.append(np.where(m, vel, 0.0).ravel())
    return np.concatenate(parts)


# ------------------------------------------------------------------ public names, defaults
def test_public_names_and_defaults():
    for name in ("EnvParams", "EnvState", "MultiRobotEnv", "scenarios", "obs_dim", "obs_layout"):
        assert hasattr(envs, name)
    for name in ("random", "crossing", "one_sided", "bilateral", "circle_swap"):
        assert callable(getattr(envs.scenarios, name))
    p = EnvParams()
    spec = dict(
        num_robots=3,
        min_team_size=0,
        arena_half_size=1.0,
        density_min=0.0,
        density_max=0.0,
        dt=0.1,
        damping=0.25,
        max_accel=1.0,
        max_speed=1.0,
        goal_radius=0.1,
        safe_distance=0.3,
        r_th=0.2,
        episode_length=50,
        obs_mode="relative",
        num_neighbors=4,
        sensing_radius=1.0,
        goal_obs_clip=2.0,
        index_slots=0,
        observe_neighbor_velocity=True,
        global_state_velocities=False,
        goal_reward=1.0,
        collision_penalty=-0.35,
        margin_penalty=-0.35,
        margin_slope=0.05,
        progress_scale=1.0,
        goal_first=True,
        terminate_on_success=False,
    )
    for field, value in spec.items():
        assert getattr(p, field) == value, field
    assert p.team_range == (3, 3)
    assert EnvParams(num_robots=8, min_team_size=2).team_range == (2, 8)
    _, state = J_RESET(KEY, P_PADDED)
    for field in ("pos", "vel", "goal", "active", "arena", "time"):
        assert hasattr(state, field)
    assert ENV.num_actions() == 2
    assert ENV.obs_dim(p) == obs_dim(p) == 2 + 2 + 4 + 4 * 5 + 1
    with pytest.raises(AttributeError):  # frozen dataclasses
        p.num_robots = 4
    with pytest.raises(AttributeError):
        state.time = 3


# ------------------------------------------------------------------ scenarios
@pytest.mark.parametrize("name", sorted(scenarios.SCENARIOS))
def test_scenario_api_and_reset_to(name):
    fn = scenarios.get(name)
    assert fn is scenarios.SCENARIOS[name]
    n, half = scenarios.scenario_arena(name)
    p = EnvParams(num_robots=n, arena_half_size=half)
    if name == "random":  # vmapped and jitted
        starts, goals = (a[0] for a in random_scenes(n, half))
    else:
        starts, goals = fn(KEYS[0])
        s2, g2 = jax.jit(fn)(KEYS[0])  # a pure function of the key, jittable
        np.testing.assert_allclose(s2, starts, atol=1e-6)
        np.testing.assert_allclose(g2, goals, atol=1e-6)
    for a in (starts, goals):
        assert isinstance(a, jax.Array)
        assert a.shape == (n, 2) and jnp.issubdtype(a.dtype, jnp.floating)
        assert np.isfinite(np.asarray(a)).all()
        assert np.abs(np.asarray(a)).max() <= half
        assert min_pair_distance(a) >= p.safe_distance

    # reset_to with the concrete scene: validated while tracing (the arrays are constants)
    obs, state = jax.jit(lambda: ENV.reset_to(starts, goals, p, half))()
    assert obs.shape == (n, obs_dim(p)) and obs.dtype == jnp.float32
    np.testing.assert_allclose(state.pos, starts, atol=1e-6)
    np.testing.assert_allclose(state.goal, goals, atol=1e-6)
    assert not np.asarray(state.vel).any() and np.asarray(state.active).all()
    assert int(state.time) == 0 and state.time.dtype == jnp.int32
    assert float(state.arena) == pytest.approx(half)


FIXED_SIZES = {
    "one_sided": range(1, 25),
    "bilateral": range(2, 25, 2),
    "circle_swap": range(2, 25),
    "crossing": [3],
}


def _jittered_sizes(name):
    return sorted({scenarios.scenario_arena(name)[0], max(FIXED_SIZES[name])})


@functools.cache
def _fixed_scenes():
    """Every fixed scene of ``FIXED_SIZES``, clean, and 64 jitters (``JITTER_TOLERANCE``) of the
    designed and the largest size, all computed in one program."""

    def scene(name, n, key=None, jitter=0.0):
        fn = scenarios.get(name)
        return fn(key, jitter=jitter) if name == "crossing" else fn(key, n, jitter=jitter)

    def every_scene(keys):
        j = scenarios.JITTER_TOLERANCE
        return {
            name: (
                [scene(name, n) for n in sizes],
                [
                    jax.vmap(lambda k, m=name, n=n: scene(m, n, k, j))(keys)
                    for n in _jittered_sizes(name)
                ],
            )
            for name, sizes in FIXED_SIZES.items()
        }

    return jax.jit(every_scene)(jax.random.split(jax.random.key(3), 64))


@pytest.mark.parametrize("name", sorted(FIXED_SIZES))
def test_fixed_scenes_inside_arena_and_separated_for_every_team_size_and_jitter(name):
    """Unjittered: at least ``WALL_MARGIN`` inside the walls and pairwise >= 0.3 m. With any
    jitter up to ``JITTER_TOLERANCE`` (0.05 m per axis): the worst case, where every point moves
    to the corner of its jitter box that brings it closest to another, still keeps 0.3 m and stays
    inside the arena; so do 64 random jitters of the designed size and of the largest one."""
    j = scenarios.JITTER_TOLERANCE
    assert j == 0.05
    clean, jittered = _fixed_scenes()[name]
    for n, (starts, goals) in zip(FIXED_SIZES[name], clean, strict=True):
        assert scenarios.scenario_arena(name, n)[0] == n
        half = scenarios.scenario_arena(name, n)[1]
        assert starts.shape == goals.shape == (n, 2)
        envs.validate_params(EnvParams(num_robots=n, arena_half_size=half))  # the world fits it
        for x in (starts, goals):
            x = np.asarray(x, np.float64)
            assert half - np.abs(x).max() >= scenarios.WALL_MARGIN - 1e-6, (name, n)
            assert min_pair_distance(x) >= 0.3, (name, n)
            gap = np.maximum(np.abs(x[:, None] - x[None]) - 2 * j, 0.0)
            worst = np.sqrt((gap**2).sum(-1)) + np.diag(np.full(n, np.inf))
            assert worst.min() >= 0.3 - 1e-6, (name, n, worst.min())
    for n, (js, jg) in zip(_jittered_sizes(name), jittered, strict=True):
        half = scenarios.scenario_arena(name, n)[1]
        for x in (js, jg):
            assert np.abs(np.asarray(x)).max() <= half, (name, n)
            assert min_pair_distance(x).min() >= 0.3, (name, n)
        envs.validate_scene(js[0], jg[0], EnvParams(num_robots=n, arena_half_size=half), half)


def test_fixed_scene_jitter_is_deterministic_bounded_and_key_dependent():
    s0, g0 = scenarios.one_sided(None, 9)
    sa, ga = scenarios.one_sided(jax.random.key(1), 9, jitter=0.02)
    sb, gb = scenarios.one_sided(jax.random.key(1), 9, jitter=0.02)
    sc, _ = scenarios.one_sided(jax.random.key(2), 9, jitter=0.02)
    assert_trees_equal((sa, ga), (sb, gb))
    assert not np.allclose(sa, sc)
    assert 0 < np.abs(np.asarray(sa) - np.asarray(s0)).max() <= 0.02 + 1e-6
    assert 0 < np.abs(np.asarray(ga) - np.asarray(g0)).max() <= 0.02 + 1e-6
    # no key or no jitter: the clean scene
    assert_trees_equal(scenarios.one_sided(jax.random.key(1), 9), (s0, g0))


def test_scene_geometry_circle_bilateral_one_sided_crossing():
    s, g = scenarios.circle_swap(None, num_robots=5, radius=0.7)
    np.testing.assert_allclose(g, -s, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 0.7, atol=1e-6)
    s, _ = scenarios.circle_swap(None, 24)  # neighbours CIRCLE_SPACING apart on a larger circle
    np.testing.assert_allclose(np.linalg.norm(s[1] - s[0]), scenarios.CIRCLE_SPACING, atol=1e-5)
    s, g = scenarios.bilateral(None, num_robots=12)
    np.testing.assert_allclose(g[:, 0], -s[:, 0], atol=1e-6)
    np.testing.assert_allclose(g[:, 1], s[:, 1], atol=1e-6)
    assert (np.asarray(s)[:6, 0] < 0).all() and (np.asarray(s)[6:, 0] > 0).all()
    s, g = scenarios.one_sided(None, 6)  # left columns to the mirrored grid, reversed
    assert (np.asarray(s)[:, 0] < 0).all() and (np.asarray(g)[:, 0] > 0).all()
    np.testing.assert_allclose(np.asarray(g), np.asarray(s)[::-1] * [-1, 1], atol=1e-6)
    # arenas at the documented densities
    assert scenarios.scenario_arena("one_sided", 24)[1] == pytest.approx(2.0)
    assert scenarios.scenario_arena("bilateral", 12)[1] == pytest.approx(math.sqrt(6) / 2)
    assert scenarios.scenario_arena("one_sided", 6)[1] == 1.0

    def crosses(s, g, i, j):
        m = np.stack([g[i] - s[i], -(g[j] - s[j])], axis=1)
        t = np.linalg.solve(m, s[j] - s[i])
        return bool(np.all((t > 0) & (t < 1)))

    s, g = (np.asarray(a, np.float64) for a in scenarios.crossing())
    assert all(crosses(s, g, i, j) for i in range(3) for j in range(i + 1, 3))
    s, g = (np.asarray(a, np.float64) for a in scenarios.one_sided(None, 4))
    assert all(crosses(s, g, i, j) for i in range(4) for j in range(i + 1, 4))


@pytest.mark.parametrize("n", [3, 12, 24])
def test_random_scenes_separated_at_the_highest_accepted_density(n):
    """At the smallest arena ``validate_params`` accepts (the placement capacity), every scene
    is inside the arena, separated, and every key gives a different scene."""
    half = smallest_accepted_half(n)
    envs.validate_params(EnvParams(num_robots=n, arena_half_size=half))
    starts, goals = random_scenes(n, half)
    for a in (starts, goals):
        assert a.shape == (NKEYS, n, 2)
        assert np.abs(np.asarray(a)).max() <= half
        assert min_pair_distance(a).min() >= 0.3
    assert len(np.unique(np.asarray(starts).reshape(NKEYS, -1), axis=0)) == NKEYS
    assert not np.allclose(starts, goals)


def test_random_scenes_are_uniform_and_deterministic():
    """Default arena, 3 robots: the coordinates of every robot fill the arena evenly (8 bins,
    each within 12 % of its share, about 4 standard deviations) with a mean near 0."""
    starts, goals = random_scenes(3, 1.0)
    x = np.concatenate([np.asarray(starts).ravel(), np.asarray(goals).ravel()])
    counts = np.histogram(x, bins=8, range=(-1, 1))[0]
    np.testing.assert_allclose(counts, len(x) / 8, rtol=0.12)
    assert abs(x.mean()) < 0.03
    assert_trees_equal((starts, goals), random_scenes(3, 1.0))


def test_mirror_scenes_reflect_the_starts_and_leave_random_scenes_unchanged():
    """``mirror_fraction``: about that share of the training scenes has every active goal its
    start reflected across one of the four symmetry lines of the square (so the goals keep the
    starts' distances and the arena), all four lines occur, and at 0 the scenes are exactly the
    random ones (the mirror draw has its own key stream)."""
    base = EnvParams(num_robots=8, min_team_size=2, density_min=0.75, density_max=1.75)
    draw = jax.jit(jax.vmap(ENV.sample_scene, in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(3), 400)
    plain = draw(keys, base)
    mixed = draw(keys, base.replace(mirror_fraction=0.5))
    np.testing.assert_array_equal(plain[0], mixed[0])  # same starts, teams and arenas
    np.testing.assert_array_equal(plain[2], mixed[2])
    starts, goals, active, h = (np.asarray(a) for a in mixed)
    random_goals = np.asarray(plain[1])
    lines = [np.diag([1.0, -1.0]), np.diag([-1.0, 1.0]), np.eye(2)[::-1], -np.eye(2)[::-1]]
    seen, mirrored = set(), 0
    for i in range(len(keys)):
        a = active[i]
        if np.array_equal(goals[i], random_goals[i]):
            continue
        mirrored += 1
        hits = [k for k, m in enumerate(lines) if np.allclose(goals[i][a], starts[i][a] @ m.T)]
        assert len(hits) >= 1
        seen.add(hits[0])
        assert np.abs(goals[i][a]).max() <= h[i] + 1e-6
        assert min_pair_distance(goals[i], a).min() >= 0.3 - 1e-5
        np.testing.assert_array_equal(goals[i][~a], random_goals[i][~a])
    assert 0.4 < mirrored / len(keys) < 0.6 and seen == {0, 1, 2, 3}
    with pytest.raises(ValueError, match=r"mirror_fraction must be in \[0, 1\]"):
        ENV.reset(keys[0], base.replace(mirror_fraction=1.5))


def test_lane_scenes_are_the_fixed_scenes_turned_and_jittered_in_their_own_arena():
    """``lane_fraction``: about that share of the training scenes is ``one_sided(n)`` or
    ``bilateral(n)`` (``one_sided`` for an odd team) at the episode's team size, turned by a
    multiple of 90 degrees (all four occur) and jittered by at most ``lane_jitter``, in that
    scene's arena, robots ``safe_distance`` apart; the other scenes are exactly the plain ones
    (the lane draw has its own key stream)."""
    base = EnvParams(num_robots=12, min_team_size=2, density_min=0.75, density_max=1.75)
    draw = jax.jit(jax.vmap(ENV.sample_scene, in_axes=(0, None)))
    keys = jax.random.split(jax.random.PRNGKey(5), 400)
    plain = [np.asarray(a) for a in draw(keys, base)]
    mixed = [np.asarray(a) for a in draw(keys, base.replace(lane_fraction=0.5))]
    np.testing.assert_array_equal(plain[2], mixed[2])  # the same teams
    turns = [np.array([[1, 0], [0, 1]]), np.array([[0, -1], [1, 0]])]
    turns += [-t for t in turns]
    lanes, seen_turns, seen_kinds = 0, set(), set()
    for i in range(len(keys)):
        starts, goals, active, h = (m[i] for m in mixed)
        if np.array_equal(starts, plain[0][i]):
            np.testing.assert_array_equal(goals, plain[1][i])
            assert h == plain[3][i]
            continue
        lanes += 1
        n = int(active.sum())
        fits = []
        for name in ("one_sided", "bilateral") if n % 2 == 0 else ("one_sided",):
            s0, g0 = (np.asarray(x) for x in scenarios.get(name)(None, n))
            for k, t in enumerate(turns):
                ds, dg = starts[:n] - s0 @ t.T, goals[:n] - g0 @ t.T
                if max(np.abs(ds).max(), np.abs(dg).max()) <= 0.05 + 1e-6:
                    fits.append((name, k))
                    assert h == pytest.approx(scenarios.scenario_arena(name, n)[1])
        assert len(fits) == 1, (i, n, fits)
        seen_kinds.add(fits[0][0])
        seen_turns.add(fits[0][1])
        assert np.abs(starts[:n]).max() <= h and np.abs(goals[:n]).max() <= h
        assert min(min_pair_distance(starts[:n]).min(), min_pair_distance(goals[:n]).min()) >= 0.3
        np.testing.assert_array_equal(starts[n:], plain[0][i][n:])  # padded slots untouched
    assert 0.4 < lanes / len(keys) < 0.6
    assert seen_turns == {0, 1, 2, 3} and seen_kinds == {"one_sided", "bilateral"}
    with pytest.raises(ValueError, match=r"lane_fraction must be in \[0, 1\]"):
        ENV.reset(keys[0], base.replace(lane_fraction=-0.1))
    with pytest.raises(ValueError, match=r"lane_jitter must be in \[0, 0.05\]"):
        ENV.reset(keys[0], base.replace(lane_fraction=0.25, lane_jitter=0.06))
    ENV.reset(keys[0], base.replace(lane_jitter=0.06))  # no lane scene: any jitter is unused


def test_lane_tables_hold_each_team_size_padded():
    starts, goals, half = scenarios.lane_tables(6)
    assert starts.shape == goals.shape == (2, 7, 6, 2) and half.shape == (2, 7)
    for n in range(1, 7):
        s, g = scenarios.bilateral(None, n) if n % 2 == 0 else scenarios.one_sided(None, n)
        np.testing.assert_allclose(starts[1, n, :n], s)
        np.testing.assert_allclose(goals[1, n, :n], g)
        np.testing.assert_allclose(starts[0, n, :n], scenarios.one_sided(None, n)[0])
        assert not starts[:, n, n:].any() and not goals[:, n, n:].any()
    with pytest.raises(ValueError, match="num_slots must be an int >= 1"):
        scenarios.lane_tables(0)


def test_random_partial_team_separates_only_the_active_robots():
    active = np.array([1, 1, 1, 0, 0, 0, 0, 0], bool)
    half = smallest_accepted_half(3)  # sized for the 3 active robots, not the 8 slots
    starts, goals = random_scenes(8, half, active=active)
    for a in (starts, goals):
        assert min_pair_distance(a, active).min() >= 0.3
        assert np.abs(np.asarray(a)).max() <= half
    # the unconstrained slots are not separated: the 8 slots would not fit this arena
    assert min_pair_distance(starts).min() < 0.3


def test_random_fallback_unneeded_at_accepted_densities_and_separates_when_reached(monkeypatch):
    """At the highest accepted density the parallel rejection always succeeds within its
    default draws (a fallback that marks its scenes, 1000 m away, never shows); cut to one draw
    per robot (``max_tries=1``), the grid fallback takes over most scenes and separates them."""
    n = 24
    half = smallest_accepted_half(n)
    grid = scenarios._grid_fallback
    monkeypatch.setattr(scenarios, "_grid_fallback", lambda *args: grid(*args) + 1000.0)
    draw = lambda max_tries: np.asarray(
        jax.jit(jax.vmap(lambda k: scenarios.random(k, n, half, 0.3, max_tries)))(KEYS[:200])
    )
    assert np.abs(draw(None)).max() <= half
    cut = draw(1)  # [2, 200, n, 2] starts, goals
    fell_back = (cut > 500).all(axis=(2, 3))
    assert fell_back.mean() > 0.5 and ((cut > 500).any(axis=(2, 3)) == fell_back).all()
    cut = np.where(fell_back[..., None, None], cut - 1000.0, cut)
    for a in cut:
        assert min_pair_distance(a).min() >= 0.3
        assert np.abs(a).max() <= half + 1e-4


def test_random_bad_arguments_name_the_argument():
    with pytest.raises(ValueError, match="num_robots"):
        scenarios.random(KEY, 0)
    with pytest.raises(ValueError, match="max_tries"):
        scenarios.random(KEY, 3, max_tries=0)
    with pytest.raises(ValueError, match=r"active must have shape \[num_robots=3\]"):
        scenarios.random(KEY, 3, active=jnp.ones(4, bool))


def test_unknown_scenario_and_bad_sizes_are_refused():
    with pytest.raises(ValueError, match="unknown scenario 'nope'") as err:
        scenarios.get("nope")
    for name in ("random", "crossing", "one_sided", "bilateral", "circle_swap"):
        assert name in str(err.value)
    with pytest.raises(ValueError, match="nope"):
        scenarios.scenario_arena("nope")
    with pytest.raises(ValueError, match="num_robots"):
        scenarios.bilateral(None, num_robots=5)
    with pytest.raises(ValueError, match="crossing is a 3-robot scene"):
        scenarios.scenario_arena("crossing", 4)


# ------------------------------------------------------------------ reset: teams and arenas
def test_reset_draws_every_team_size_and_arenas_at_the_density_formula():
    p = P_PADDED  # teams of 2 to 5 in 5 slots, 1 to 3 robots/m^2
    obs, st = J_VRESET(KEYS, p)
    n = np.asarray(st.active).sum(axis=1)
    np.testing.assert_array_equal(np.asarray(st.active), np.arange(5) < n[:, None])  # prefix
    counts = np.bincount(n, minlength=6)
    assert counts[:2].sum() == 0 and (counts[2:] > 90).all(), counts  # 125 expected each
    h = np.asarray(st.arena, np.float64)
    density = n / (2 * h) ** 2  # h = sqrt(n / density) / 2
    assert (density >= 1.0 - 1e-4).all() and (density <= 3.0 + 1e-4).all()
    assert density.min() < 1.05 and density.max() > 2.95 and abs(density.mean() - 2.0) < 0.1
    act = np.asarray(st.active)
    for field in (st.pos, st.goal):
        x = np.asarray(field)
        assert (np.abs(x) <= h[:, None, None] + 1e-6)[act].all()
        assert min_pair_distance(x, act).min() >= p.safe_distance
    assert not np.asarray(st.vel).any() and not np.asarray(st.time).any()
    assert not np.asarray(obs)[~act].any() and np.asarray(obs)[act].any()
    # a team-size range in the fixed arena: every size, always the same arena
    _, sf = J_VRESET(KEYS, p.replace(density_min=0.0, density_max=0.0, arena_half_size=0.9))
    assert set(np.asarray(sf.active).sum(axis=1)) == {2, 3, 4, 5}
    np.testing.assert_allclose(np.asarray(sf.arena), 0.9)


@pytest.mark.parametrize(
    "kwargs, accepted",
    [
        (dict(num_robots=12, arena_half_size=0.8), True),  # bilateral's old arena
        (dict(num_robots=3, arena_half_size=smallest_accepted_half(3)), True),
        (dict(num_robots=3, arena_half_size=0.3), False),
        (dict(num_robots=14, arena_half_size=0.8), False),
        (dict(density_min=CAP / 2, density_max=CAP), True),
        (dict(density_min=1.0, density_max=CAP * 1.01), False),
    ],
    ids=["12_in_0.8", "3_at_capacity", "3_in_0.3", "14_in_0.8", "density", "too_dense"],
)
def test_reset_separates_robots_whenever_params_are_accepted(kwargs, accepted):
    """``validate_params`` either refuses a team and arena up front, naming the field, or every
    scene ``reset`` draws keeps the robots ``safe_distance`` apart: in a fixed arena
    ``scenarios.random(key, num_robots, arena_half_size, safe_distance)``, with a density range
    (``P_PADDED``'s teams) ``reset`` itself."""
    p = P_PADDED.replace(**kwargs) if "density_max" in kwargs else EnvParams(**kwargs)
    if not accepted:
        with pytest.raises(ValueError, match=r"EnvParams(\.density_max|: arena_half_size)"):
            envs.validate_params(p)
        return
    envs.validate_params(p)
    if "density_max" in kwargs:
        _, st = J_VRESET(KEYS, p)
        scenes, act, half = (st.pos, st.goal), np.asarray(st.active), np.asarray(st.arena)
    else:
        scenes = random_scenes(p.num_robots, p.arena_half_size)
        act, half = None, np.full(NKEYS, p.arena_half_size)
    for x in scenes:
        assert min_pair_distance(x, act).min() >= p.safe_distance
        assert (np.abs(np.asarray(x)) <= half[:, None, None] + 1e-6).all()


# ------------------------------------------------------------------ jit, vmap, determinism


def _rollout(seed, params, state, steps, batched):
    """``steps`` jitted, batched steps with random actions (5% NaN); stacked outputs."""
    num_envs, n = state.pos.shape[:2]
    rng = np.random.default_rng(seed)
    key = jax.random.key(seed)
    outs = []
    for _ in range(steps):
        key, ks = jax.random.split(key)
        action = rng.uniform(-3.0, 3.0, (num_envs, n, 2)).astype(np.float32)
        action[rng.random((num_envs, n)) < 0.05] = np.nan
        action = jnp.asarray(action)
        if batched:
            out = J_STEP_BATCH(ks, state, action, params)
        else:
            out = J_VSTEP(jax.random.split(ks, num_envs), state, action, params)
        obs, state, reward, term, trunc, info = out
        before = info["final_state"]  # the state the step acted on (before any reset)
        outs.append((obs, reward, term, trunc, info, state.pos, state.active, before.active))
    return jax.tree.map(lambda *x: np.stack(x), *outs)


@pytest.mark.parametrize("batched", [False, True], ids=["vmap_step", "step_batch"])
def test_shapes_and_finiteness_under_jit_and_vmap(batched):
    p = P_PADDED
    b, t, n, d = B, 45, p.num_robots, obs_dim(p)
    _, st = reset_batch(KEY, p, b)
    obs, reward, term, trunc, info, pos, active, acted = _rollout(0, p, st, t, batched)
    arena = np.asarray(info["final_state"].arena)
    assert obs.shape == (t, b, n, d) and obs.dtype == jnp.float32
    assert reward.shape == (t, b, n) and reward.dtype == jnp.float32
    assert term.shape == trunc.shape == (t, b) and term.dtype == trunc.dtype == jnp.bool_
    for name in ("reached", "collisions", "invalid_action"):
        assert info[name].shape == (t, b, n) and info[name].dtype == jnp.bool_, name
    assert info["min_distance"].shape == info["collision_pairs"].shape == (t, b)
    assert info["goal_distance"].shape == (t, b, n)
    assert info["final_obs"].shape == (t, b, n, d)
    for a in (obs, reward, info["final_obs"], info["goal_distance"], pos):
        assert np.isfinite(np.asarray(a)).all()
    assert np.asarray(info["invalid_action"]).any()  # NaN actions were injected and flagged
    assert not np.asarray(info["invalid_action"])[~acted].any()
    final_pos = np.asarray(info["final_state"].pos)
    assert (np.abs(final_pos) <= arena[..., None, None] + 1e-6)[acted].all()
    # inactive slots: zero observation rows, rewards and flags
    assert not obs[~active].any() and not reward[~acted].any()
    assert not np.asarray(info["reached"])[~acted].any()
    assert len(np.unique(active.sum(-1))) > 1  # several team sizes in play
    # time-limit truncation at steps 20 and 40, every world
    ends = np.isin(np.arange(1, t + 1), [20, 40])
    np.testing.assert_array_equal(np.asarray(trunc).all(axis=1), ends)
    assert not np.asarray(trunc)[~ends].any() and not np.asarray(term).any()


def test_same_key_same_rollout_different_keys_different_scenes():
    p = P_PADDED
    _, st = reset_batch(KEY, p, B)
    _, st1 = reset_batch(jax.random.key(1), p, B)
    for batched in (True, False):
        a = _rollout(0, p, st, 22, batched)
        b = _rollout(0, p, st, 22, batched)
        c = _rollout(1, p, st1, 22, batched)
        assert_trees_equal(a, b)
        assert not np.allclose(a[5], c[5])  # positions differ
    # reset: same key same scene (team, arena, positions), different keys different scenes
    _, s1 = J_RESET(KEY, p)
    _, s2 = J_RESET(KEY, p)
    assert_trees_equal(s1, s2)
    _, s3 = J_RESET(jax.random.key(1), p)
    assert not np.allclose(s1.pos, s3.pos) and not np.allclose(s1.goal, s3.goal)
    _, sb = J_VRESET(KEYS, p)
    assert len(np.unique(np.asarray(sb.pos).reshape(NKEYS, -1), axis=0)) == NKEYS
    assert len(np.unique(np.asarray(sb.arena))) > 0.95 * NKEYS  # team size and density


# ------------------------------------------------------------------ dynamics and reward
def _scene_reward_cases():
    """Five slots, all at rest: 0 sits on its goal with 1 colliding with it (case order: goal
    wins over collision), 2 is inside 1's safety margin only, 3 is far away (progress), and
    inactive slot 4 sits right on top of 3 (it must change nothing)."""
    pos = [[0.0, 0.0], [0.2, 0.0], [0.2, 0.42], [-0.8, -0.8], [-0.8, -0.75]]
    goal = [[0.0, 0.0], [0.9, 0.9], [0.2, -0.9], [0.8, -0.8], [-0.8, -0.75]]
    return pos, goal, [True, True, True, True, False]


def _check_rollout(p, state, policy, steps, key, counts, use_step=True):
    """Steps the JAX world and the NumPy reference side by side, feeding the JAX state back."""
    for _ in range(steps):
        key, ka, ks = jax.random.split(key, 3)
        action = policy(np.asarray(state.pos), np.asarray(state.goal), ka)
        act = np.asarray(state.active)
        ref = ref_step(state.pos, state.vel, state.goal, action, act, state.arena, p)
        fn = J_STEP if use_step else J_STEP_ENV
        obs, new, reward, term, trunc, info = fn(ks, state, jnp.asarray(action, jnp.float32), p)
        done = bool(term) or bool(trunc)
        after = info["final_state"] if use_step else new
        final_obs = info["final_obs"] if use_step else obs
        assert int(after.time) == int(state.time) + 1

        ok = act & ~ref["wall_ambiguous"]
        np.testing.assert_allclose(np.asarray(after.pos)[ok], ref["pos"][ok], atol=1e-5)
        np.testing.assert_allclose(np.asarray(after.vel)[ok], ref["vel"][ok], atol=1e-5)
        assert_trees_equal((after.goal, after.active, after.arena), (state.goal, act, state.arena))
        sure = ~ref["ambiguous"]
        np.testing.assert_allclose(np.asarray(reward)[sure], ref["reward"][sure], atol=2e-5)
        for name in ("reached", "collisions"):
            np.testing.assert_array_equal(np.asarray(info[name])[sure], ref[name][sure])
        np.testing.assert_array_equal(np.asarray(info["invalid_action"]), ref["invalid"])
        np.testing.assert_allclose(info["goal_distance"], ref["goal_distance"], atol=1e-5)
        np.testing.assert_allclose(float(info["min_distance"]), ref["min_distance"], atol=1e-5)
        if not ref["ambiguous_pairs"]:
            assert int(info["collision_pairs"]) == ref["collision_pairs"]
        # observation and global state of the new state (before any reset); a wall hit too
        # close to call changes a velocity, and so the observations of everyone near it
        if not ref["wall_ambiguous"].any():
            want, tie = ref_obs(ref["pos"], ref["vel"], after.goal, act, after.arena, p)
            np.testing.assert_allclose(np.asarray(final_obs)[~tie], want[~tie], atol=1e-5)
        np.testing.assert_allclose(
            J_GLOBAL(after, p),
            ref_global_state(np.nan_to_num(ref["pos"]), ref["vel"], after.goal, act, p),
            atol=1e-5,
        )
        assert bool(trunc) == (int(after.time) >= p.episode_length)
        assert not bool(term)

        for c in range(4):
            counts["case"][c] += int(((ref["case"] == c) & sure).sum())
        counts["wall"] += int((ref["wall"] & ok).sum())
        counts["speed"] += int(ref["speed_capped"].sum())
        counts["invalid"] += int(ref["invalid"].sum())
        counts["resets"] += int(done)
        counts["inactive"] += int((~act).sum())
        if use_step and done:
            assert int(new.time) == 0 and not np.asarray(new.vel).any()
            np.testing.assert_allclose(obs, J_OBS(new, p), atol=1e-6)
        state = new
    return state


def _random_policy(pos, goal, key):
    k1, k2 = jax.random.split(key)
    a = np.array(jax.random.uniform(k1, pos.shape, minval=-2.5, maxval=2.5))
    bad = np.asarray(jax.random.uniform(k2, (pos.shape[0],))) < 0.08
    a[bad] = [np.nan, 0.3]
    return a


def test_dynamics_and_reward_match_numpy_reference():
    counts = collections.defaultdict(int, case=[0, 0, 0, 0])

    def seek_policy(pos, goal, key):
        return 4.0 * (goal - pos) + np.asarray(jax.random.normal(key, pos.shape)) * 0.3

    # All in P_PADDED's five slots (past its 20-step time limit, step_env just keeps going).
    # 1. random padded teams in per-episode arenas, random actions, three episodes (auto-reset)
    p = P_PADDED
    _, st = J_RESET(jax.random.key(11), p)
    _check_rollout(p, st, _random_policy, 60, jax.random.key(12), counts)
    assert counts["resets"] == 3 and counts["inactive"] > 0

    # 2. crowded swap: five robots drive through each other, collide, then reach their goals
    s, g = scenarios.circle_swap(jax.random.key(3), num_robots=5, radius=0.5, jitter=0.03)
    _check_rollout(p, make_state(s, g), seek_policy, 60, jax.random.key(13), counts, False)

    # 3. walls of a 0.7 m arena: every robot pushes outwards (and into a corner) at full thrust
    s = [[0.63, 0.0], [-0.6, 0.63], [0.2, -0.64], [0.0, 0.0], [0.5, 0.5]]
    g = [[0.0, 0.5], [0.5, 0.0], [-0.5, 0.0], [0.0, 0.0], [0.0, 0.0]]
    push = np.array([[1.0, 0.2], [-1.0, 1.0], [0.3, -1.0], [1.0, 1.0], [-1.0, 1.0]]) * 2.0
    st = make_state(s, g, active=[True, True, True, False, True], arena=0.7)
    steps = iter(range(10**6))

    def wall_policy(pos, goal, key):
        return push if next(steps) < 12 else _random_policy(pos, goal, key)

    _check_rollout(p, st, wall_policy, 25, jax.random.key(14), counts, False)

    # 4. every reward case at once, under non-default parameters, with an inactive slot
    pc = P_PADDED.replace(
        dt=0.05,
        damping=0.1,
        max_accel=2.0,
        max_speed=0.6,
        goal_radius=0.15,
        r_th=0.25,
        arena_half_size=1.1,
        goal_reward=2.0,
        collision_penalty=-0.5,
        margin_penalty=-0.3,
        margin_slope=0.1,
        progress_scale=1.5,
        margin_progress=0.5,
    )
    pos, goal, active = _scene_reward_cases()
    ref = ref_step(pos, np.zeros((5, 2)), goal, np.zeros((5, 2)), active, 1.1, pc)
    assert list(ref["case"]) == [GOAL, COLLISION, MARGIN, PROGRESS, -1]
    st = make_state(pos, goal, active=active, arena=1.1)
    _, _, reward, *_ = J_STEP_ENV(KEY, st, jnp.zeros((5, 2)), pc)
    d_margin = 0.42 - pc.safe_distance
    np.testing.assert_allclose(reward, [2.0, -0.5, -0.3 + 0.1 * d_margin, 0.0, 0.0], atol=1e-5)
    thrust = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0], [1.0, 1.0]]) * 2.0
    steps = iter(range(10**6))

    def thrust_policy(pos, goal, key):  # full thrust: reaches the speed cap
        return thrust if next(steps) < 12 else _random_policy(pos, goal, key)

    _check_rollout(pc, st, thrust_policy, 40, jax.random.key(15), counts, False)

    assert min(counts["case"]) >= 3, counts
    assert counts["wall"] >= 5 and counts["speed"] >= 5 and counts["invalid"] >= 5, counts


def _pair(pos, goal, vel=None) -> EnvState:
    """Two robots in the default three slots; the third, inactive, sits on top of robot 0."""
    vel = np.zeros((2, 2)) if vel is None else vel
    pad = lambda a: np.concatenate([np.asarray(a, float), np.asarray(a, float)[:1]])
    return make_state(pad(pos), pad(goal), pad(vel), active=[True, True, False])


def test_reward_cases_one_by_one():
    """Each case of Eq. (13) with hand-computed values, default parameters, robots at rest."""
    p = EnvParams()
    zero = jnp.zeros((3, 2))

    def rew(pos, goal, vel=None):
        r = np.asarray(J_STEP_ENV(KEY, _pair(pos, goal, vel), zero, p)[2])
        assert r[2] == 0.0  # the inactive slot
        return r[:2]

    far_goal = [[0.9, 0.9], [-0.9, -0.9]]
    # collision: 0.25 apart -> -0.35 for both
    np.testing.assert_allclose(rew([[0, 0], [0.25, 0]], far_goal), [-0.35, -0.35], atol=1e-6)
    # margin: 0.38 apart, d = 0.08 -> -0.35 + 0.05 * 0.08
    np.testing.assert_allclose(rew([[0, 0], [0.38, 0]], far_goal), [-0.346] * 2, atol=1e-6)
    # goal wins over collision
    np.testing.assert_allclose(rew([[0, 0], [0.25, 0]], [[0.05, 0], [0.9, 0.9]])[0], 1.0)
    # progress, on the new state: moving at 0.5 m/s along x towards the goal
    vel = [[0.5, 0.0], [0.0, 0.0]]
    r = rew([[-0.5, 0.0], [0.5, 0.5]], [[0.5, 0.0], [0.5, -0.5]], vel)
    step = 0.75 * 0.5 * 0.1  # (1 - damping) v dt
    np.testing.assert_allclose(r, [step, 0.0], atol=1e-6)
    # collision is evaluated on the new state: approaching robots that end up 0.275 apart
    vel = [[0.2, 0.0], [-0.2, 0.0]]
    r = rew([[-0.1525, 0.0], [0.1525, 0.0]], far_goal, vel)
    np.testing.assert_allclose(r, [-0.35, -0.35], atol=1e-6)


def test_margin_progress_adds_the_progress_term_inside_the_margin():
    """margin_progress=1: inside the margin the progress reward is kept and the margin term added
    (0: replaced, Eq. (13)); with margin_slope * r_th = -margin_penalty the reward is continuous at
    the margin's edge."""
    zero = jnp.zeros((3, 2))
    vel = [[0.5, 0.0], [0.0, 0.0]]  # robot 0 moves towards its goal, robot 1 at rest
    goal = [[0.9, 0.0], [0.0, 0.9]]
    step = 0.75 * 0.5 * 0.1
    base = EnvParams(progress_scale=5.0, margin_penalty=-0.5, margin_slope=2.5, r_th=0.2)

    def rew(gap, mp):
        pos = [[0.0, 0.0], [step - 0.3 - gap, 0.0]]  # robot 1 gap behind robot 0 after the step
        r = J_STEP_ENV(KEY, _pair(pos, goal, vel), zero, base.replace(margin_progress=mp))[2]
        return np.asarray(r)

    d = 0.08
    np.testing.assert_allclose(rew(d, 0.0)[0], -0.5 + 2.5 * d, atol=1e-5)
    np.testing.assert_allclose(rew(d, 1.0)[0], -0.5 + 2.5 * d + 5.0 * step, atol=1e-5)
    np.testing.assert_allclose(rew(d, 0.5)[0], -0.5 + 2.5 * d + 2.5 * step, atol=1e-5)
    np.testing.assert_allclose(rew(d, 1.0)[1], -0.5 + 2.5 * d, atol=1e-5)  # no progress at rest
    inside, outside = rew(0.2 - 1e-4, 1.0)[0], rew(0.2 + 1e-4, 1.0)[0]
    np.testing.assert_allclose(inside, outside, atol=1e-3)
    assert abs(rew(0.2 - 1e-4, 0.0)[0] - outside) > 0.1  # the paper's reading jumps there
    with pytest.raises(ValueError, match="margin_progress"):
        ENV.reset(KEY, base.replace(margin_progress=1.5))


def test_collision_first_case_order():
    """With goal_first=False a robot on its goal that is hit pays the collision penalty."""
    p = EnvParams(goal_first=False, collision_penalty=-2.0, margin_penalty=-0.2, margin_slope=1.0)
    state = _pair([[0, 0], [0.25, 0]], [[0.05, 0], [0.9, 0.9]])
    r = np.asarray(J_STEP_ENV(KEY, state, jnp.zeros((3, 2)), p)[2])
    np.testing.assert_allclose(r, [-2.0, -2.0, 0.0], atol=1e-6)
    state = _pair([[0, 0], [0.38, 0]], [[0.05, 0], [0.9, 0.9]])  # on goal, in the margin
    r = np.asarray(J_STEP_ENV(KEY, state, jnp.zeros((3, 2)), p)[2])
    np.testing.assert_allclose(r, [1.0, -0.2 + 0.08, 0.0], atol=1e-6)
    # the reference agrees, in both orders
    pos, goal = [[0, 0], [0.25, 0], [0, 0]], [[0.05, 0], [0.9, 0.9], [0.05, 0]]
    for goal_first in (True, False):
        q = p.replace(goal_first=goal_first)
        want = ref_step(pos, np.zeros((3, 2)), goal, np.zeros((3, 2)), [1, 1, 0], 1.0, q)
        got = J_STEP_ENV(KEY, _pair(pos[:2], goal[:2]), jnp.zeros((3, 2)), q)[2]
        np.testing.assert_allclose(got, want["reward"], atol=1e-6)
        assert list(want["case"]) == [GOAL if goal_first else COLLISION, COLLISION, -1]


# ------------------------------------------------------------------ padding invariance
@pytest.mark.parametrize("mode", ["relative", "paper"])
def test_padding_invariance_3_robots_in_8_slots(mode):
    """A 3-robot world inside 8 slots steps exactly like the 3-robot world (dynamics,
    observations, rewards, info, global state), over a rollout with random actions, whatever the
    inactive slots hold (random or non-finite positions, velocities, goals and actions); the
    inactive slots' observations, rewards and flags are zero."""
    base = dict(obs_mode=mode, sensing_radius=0.8)
    if mode == "paper":
        base.update(index_slots=3, observe_neighbor_velocity=False)
    p3, p8 = EnvParams(num_robots=3, **base), EnvParams(num_robots=8, **base)
    s, g = scenarios.crossing(jax.random.key(5), jitter=0.05)
    _, st3 = ENV.reset_to(s, g, p3)
    rng = np.random.default_rng(0)
    fills = {
        "random": lambda shape: rng.uniform(-3, 3, shape),
        "non-finite": lambda shape: np.where(rng.random(shape) < 0.5, np.nan, np.inf),
    }
    active = np.arange(8) < 3
    for fill in fills.values():
        pad = lambda a, f=fill: np.concatenate([np.asarray(a), f((5, 2))]).astype(np.float32)
        st8 = make_state(pad(s), pad(g), vel=pad(np.zeros((3, 2))), active=active)
        a3, a8 = st3, st8
        key = jax.random.key(1)
        for _ in range(40):
            key, ka = jax.random.split(key)
            act = np.asarray(jax.random.uniform(ka, (3, 2), minval=-1.5, maxval=1.5))
            o3, a3, r3, te3, tr3, i3 = J_STEP_ENV(KEY, a3, jnp.asarray(act), p3)
            o8, a8, r8, te8, tr8, i8 = J_STEP_ENV(KEY, a8, jnp.asarray(pad(act)), p8)
            np.testing.assert_allclose(a8.pos[:3], a3.pos, atol=1e-6)
            np.testing.assert_allclose(a8.vel[:3], a3.vel, atol=1e-6)
            np.testing.assert_allclose(o8[:3], o3, atol=1e-6)
            np.testing.assert_allclose(r8[:3], r3, atol=1e-6)
            assert not np.asarray(o8)[3:].any() and not np.asarray(r8)[3:].any()
            assert (bool(te8), bool(tr8)) == (bool(te3), bool(tr3))
            for name in ("reached", "collisions", "invalid_action", "goal_distance"):
                np.testing.assert_allclose(i8[name][:3], i3[name], atol=1e-6)
                assert not np.asarray(i8[name])[3:].any(), name
            for name in ("collision_pairs", "min_distance"):
                np.testing.assert_allclose(i8[name], i3[name], atol=1e-6)
            gs3 = np.asarray(J_GLOBAL(a3, p3)).reshape(2, 3, 2)
            gs8 = np.asarray(J_GLOBAL(a8, p8)).reshape(2, 8, 2)
            np.testing.assert_allclose(gs8[:, :3], gs3, atol=1e-6)
            assert not gs8[:, 3:].any()
    assert obs_dim(p3) == obs_dim(p8)


# ------------------------------------------------------------------ observation, global state
OBS_CONFIGS = [
    EnvParams(),
    EnvParams(num_robots=8, min_team_size=1, sensing_radius=0.6, goal_obs_clip=0.5),
    EnvParams(num_robots=6, num_neighbors=2, index_slots=4, global_state_velocities=True),
    EnvParams(num_robots=6, obs_mode="paper", index_slots=3, observe_neighbor_velocity=False),
    EnvParams(num_robots=12, obs_mode="paper", num_neighbors=5, sensing_radius=math.inf),
    EnvParams(num_robots=1, num_neighbors=2),
    EnvParams(num_robots=5, num_neighbors=0, sensing_radius=0.5),
]


@pytest.mark.parametrize(
    "p", OBS_CONFIGS, ids=lambda p: f"{p.obs_mode}-n{p.num_robots}k{p.num_neighbors}"
)
def test_observation_and_global_state_match_numpy(p):
    """Random states (random active slots, arenas 0.4-2 m, velocities) against the reference;
    the named slices read what they say; masks are 0/1, masked slots zero, visible first and
    nearest first; partly empty slots and sensing-radius cut-offs both occur where possible."""
    n, k = p.num_robots, p.num_neighbors
    width = 5 if p.observe_neighbor_velocity else 3
    d = obs_dim(p)
    lay = obs_layout(p)
    order = ["index", "vel"] + (
        ["pos", "goal_rel"] if p.obs_mode == "paper" else ["goal_rel", "walls"]
    )
    order += ["neighbors", "r_safe"]
    assert list(lay) == order
    cursor = 0
    for name in order:
        assert lay[name].start == cursor, name
        cursor = lay[name].stop
    assert cursor == d == p.index_slots + 2 + (4 if p.obs_mode == "paper" else 6) + k * width + 1

    rng = np.random.default_rng(n * 10 + k)
    b = 40
    arena = rng.uniform(0.4, 2.0, b)
    pos = rng.uniform(-1, 1, (b, n, 2)) * arena[:, None, None]
    vel = rng.uniform(-1, 1, (b, n, 2))
    goal = rng.uniform(-1, 1, (b, n, 2)) * arena[:, None, None]
    active = rng.random((b, n)) < 0.7
    active[:, 0] = True
    st = jax.vmap(make_state)(pos, goal, vel, np.zeros(b, int), active, arena)
    obs, gs = (np.asarray(a) for a in J_VIEWS(st, p))
    assert obs.shape == (b, n, d) and gs.shape == (b, ENV.global_state_dim(p))
    compared = 0
    for i in range(b):
        want, tie = ref_obs(pos[i], vel[i], goal[i], active[i], arena[i], p)
        np.testing.assert_allclose(obs[i][~tie], want[~tie], atol=1e-5)
        compared += int((~tie).sum())
        np.testing.assert_allclose(
            gs[i], ref_global_state(pos[i], vel[i], goal[i], active[i], p), atol=1e-7
        )
    assert compared >= b * n * 0.9
    act = active
    assert not obs[~act].any()
    on = obs[act]
    np.testing.assert_allclose(on[:, lay["vel"]], vel[act], atol=1e-7)
    np.testing.assert_allclose(on[:, lay["r_safe"]], p.safe_distance, atol=1e-7)
    if p.obs_mode == "paper":
        np.testing.assert_allclose(on[:, lay["pos"]], pos[act], atol=1e-6)
        np.testing.assert_allclose(on[:, lay["goal_rel"]], (goal - pos)[act], atol=1e-6)
    else:
        g = on[:, lay["goal_rel"]]
        assert (np.linalg.norm(g, axis=-1) <= p.goal_obs_clip + 1e-5).all()
        walls = on[:, lay["walls"]]
        assert (walls >= -1e-6).all() and (walls <= p.sensing_radius + 1e-6).all()
    if p.index_slots:
        idx = np.broadcast_to(np.arange(n) % p.index_slots, (b, n))[act]
        np.testing.assert_array_equal(on[:, lay["index"]].argmax(-1), idx)
    if not k:
        return
    nb = obs[..., lay["neighbors"]].reshape(b, n, k, width)
    mask = nb[..., -1]
    assert set(np.unique(mask)) <= {0.0, 1.0}
    assert not nb[mask == 0].any()  # masked slots are all zero
    dist = np.linalg.norm(nb[..., :2], axis=-1)
    vis = mask == 1
    assert (dist[vis] <= p.sensing_radius + 1e-6).all()
    assert (np.diff(mask, axis=-1) <= 0).all()  # visible slots first
    both = vis[..., 1:] & vis[..., :-1]
    assert (np.diff(dist, axis=-1)[both] >= -1e-6).all()  # nearest first
    seen = np.broadcast_to(np.minimum(act.sum(-1, keepdims=True) - 1, k), act.shape)
    assert (mask.sum(-1) <= seen)[act].all()  # at most the active others, at most k
    if n > 1 and k >= n - 1:  # more slots than others: the last ones are always empty
        assert not nb[:, :, n - 1 :].any()
    if n > 1 and math.isfinite(p.sensing_radius):  # some active robot was out of range
        assert (mask.sum(-1) < seen)[act].any()


def test_neighbor_slots_hand_scene_masks_radius_and_inactive():
    """Exact slots: robot 0 sees robot 1 (0.3 m) then robot 2 (0.45 m); robot 3 (0.7 m) is beyond
    the 0.5 m sensing radius and the inactive slots 4 and 5 (closer than all) are never seen."""
    p = EnvParams(num_robots=6, num_neighbors=4, sensing_radius=0.5)
    pos = [[0, 0], [0.3, 0], [0, 0.45], [0.7, 0], [0.1, 0.1], [0.05, 0]]
    vel = [[0.1, 0], [0, 0.2], [0, 0], [-0.1, 0], [1, 1], [1, 1]]
    st = make_state(pos, [[0.5, 0.5]] * 6, vel=vel, active=[1, 1, 1, 1, 0, 0])
    obs = np.asarray(J_OBS(st, p))
    nb = obs[:, obs_layout(p)["neighbors"]].reshape(6, 4, 5)
    np.testing.assert_allclose(nb[0, 0], [0.3, 0, -0.1, 0.2, 1], atol=1e-6)
    np.testing.assert_allclose(nb[0, 1], [0, 0.45, -0.1, 0, 1], atol=1e-6)
    assert not nb[0, 2:].any()
    np.testing.assert_allclose(nb[3, 0], [-0.4, 0, 0.1, 0.2, 1], atol=1e-6)  # only robot 1
    assert not nb[3, 1:].any()
    assert not obs[4:].any()
    walls = obs[:, obs_layout(p)["walls"]]
    np.testing.assert_allclose(walls[3], [0.3, 0.5, 0.5, 0.5], atol=1e-6)  # clipped to 0.5
    np.testing.assert_allclose(obs[0, obs_layout(p)["goal_rel"]], [0.5, 0.5], atol=1e-6)


@pytest.mark.parametrize("n", [2, 3, 4, 5])
def test_neighbor_exchange_selection_equals_top_k_including_ties(n, monkeypatch):
    """The compare-exchange selection (``EXCHANGE_MAX_OTHERS``) gives exactly ``lax.top_k``'s
    slots: on random worlds with inactive slots, finite and infinite radius, every field set, on a
    world of equal distances (ties resolved to the lower index first) and one with a NaN robot."""
    rng = np.random.default_rng(n)
    pos = rng.uniform(-1, 1, (64, n, 2))
    pos[0] = 0.4 * np.stack([np.cos(np.arange(n)), np.sin(np.arange(n))], -1)  # unit circle...
    pos[0, 0] = 0.0  # ... around robot 0: all its others 0.4 m away
    pos[1, 1] = np.nan  # a NaN robot: never seen, and the others still ranked by distance
    vel = rng.uniform(-0.4, 0.4, (64, n, 2))
    act = rng.uniform(size=(64, n)) < 0.7
    act[:2] = True
    st = jax.vmap(make_state)(pos, -pos, vel, jnp.zeros(64, jnp.int32), act)
    for p in (
        EnvParams(num_robots=n, num_neighbors=4, sensing_radius=0.9),
        EnvParams(num_robots=n, num_neighbors=1, observe_neighbor_gap=True),
        EnvParams(num_robots=n, num_neighbors=2, observe_neighbor_velocity=False,
                  observe_neighbor_gap=True, sensing_radius=math.inf),
    ):  # fmt: skip
        views = lambda p: jax.jit(jax.vmap(ENV.get_obs, (0, None)), static_argnums=1)(st, p)
        monkeypatch.setattr(envs.world, "EXCHANGE_MAX_OTHERS", 0)
        by_top_k = np.asarray(views(p))  # a new jit each time: the switch is read when tracing
        monkeypatch.setattr(envs.world, "EXCHANGE_MAX_OTHERS", n)
        by_exchange = np.asarray(views(p))
        np.testing.assert_array_equal(by_exchange, by_top_k)
        assert by_top_k[:, :, obs_layout(p)["neighbors"]].any()


@pytest.mark.parametrize("n", [3, 5])  # the compare-exchange and the top_k selection
def test_infinite_radius_never_sees_inactive_slots_or_itself(n):
    """With ``sensing_radius=inf`` a robot sees every active other and nothing else: the slots
    left over (inactive robots, itself) stay masked and zero."""
    p = EnvParams(num_robots=n, num_neighbors=3, sensing_radius=math.inf)
    pos = [[0, 0], [0.5, 0], [0, 0.5], [0.5, 0.5], [-0.5, 0]][:n]
    st = make_state(pos, pos, active=[1, 1] + [0] * (n - 2))
    nb = np.asarray(J_OBS(st, p))[:, obs_layout(p)["neighbors"]].reshape(n, 3, 5)
    np.testing.assert_allclose(nb[0, 0], [0.5, 0, 0, 0, 1], atol=1e-6)
    np.testing.assert_allclose(nb[1, 0], [-0.5, 0, 0, 0, 1], atol=1e-6)
    assert not nb[:2, 1:].any() and not nb[2:].any()


# ------------------------------------------------------------------ the steps left
def test_time_left_observation_counts_down_the_steps_left_in_steps_not_shares():
    """``observe_time_left`` adds one column before ``r_safe``: ``min(T - t, H) / H`` for every
    active slot (0 in the inactive ones), 1 while at least H steps are left and 0 once the limit
    is reached, so an 80-step and a 50-step episode read the same 50 steps before their end. Off,
    the layout has no such column."""
    assert "time_left" not in obs_layout(EnvParams())
    for mode in ("relative", "paper"):
        p = EnvParams(num_robots=4, obs_mode=mode, episode_length=80, observe_time_left=True)
        base = obs_layout(p.replace(observe_time_left=False))
        lay = obs_layout(p)
        assert lay["time_left"] == slice(base["r_safe"].start, base["r_safe"].start + 1)
        assert lay["r_safe"].start == lay["time_left"].stop
        assert obs_dim(p) == base["r_safe"].stop + 1
    p = EnvParams(num_robots=4, episode_length=80, observe_time_left=True, time_left_horizon=50)
    short = p.replace(episode_length=50)
    s, g = scenarios.random(jax.random.key(3), 4)
    active = np.array([True, True, True, False])
    col = obs_layout(p)["time_left"]
    for t in (0, 29, 30, 31, 55, 79, 80):
        obs = np.asarray(ENV.get_obs(make_state(s, g, time=t, active=active), p))
        want = min(80 - t, 50) / 50
        np.testing.assert_allclose(obs[:3, col], want, atol=1e-7)
        assert not obs[3].any()
        same = np.asarray(ENV.get_obs(make_state(s, g, time=max(t - 30, 0)), short))
        if t >= 30:
            np.testing.assert_allclose(same[:, col], want, atol=1e-7)
    without = np.asarray(ENV.get_obs(make_state(s, g, time=7), p.replace(observe_time_left=False)))
    with_ = np.asarray(ENV.get_obs(make_state(s, g, time=7), p))
    np.testing.assert_array_equal(np.delete(with_, col.start, axis=1), without)


def test_timeout_penalty_lands_once_on_the_limit_step_on_the_robots_not_at_their_goal():
    """The penalty is added on the step reaching ``episode_length`` only, to each active robot
    outside ``goal_radius`` then; a robot on its goal, an inactive slot and every earlier step
    keep Eq. (13)'s reward."""
    g = np.array([[0.5, 0.5], [-0.5, 0.5], [0.5, -0.5]])
    pos = np.array([[0.5, 0.5], [-0.5, -0.5], [-0.8, -0.8]])
    p = EnvParams(episode_length=10, timeout_penalty=-3.0)
    zero = jnp.zeros((3, 2))
    for t, hit in ((8, False), (9, True)):
        st = make_state(pos, g, time=t, active=[True, True, False])
        _, _, r, _, trunc, info = J_STEP_ENV(KEY, st, zero, p)
        _, _, r0, _, _, _ = J_STEP_ENV(KEY, st, zero, p.replace(timeout_penalty=0.0))
        assert bool(trunc) == hit and list(np.asarray(info["reached"])) == [True, False, False]
        np.testing.assert_allclose(np.asarray(r) - np.asarray(r0), [0, -3.0 * hit, 0], atol=1e-6)


# ------------------------------------------------------------------ the six-value step
def test_truncation_and_termination():
    p = EnvParams()
    s, g = scenarios.crossing()
    _, st = ENV.reset_to(s, g, p)
    st = st.replace(time=jnp.int32(45))
    for t in range(46, 52):
        _, st, _, term, trunc, _ = J_STEP_ENV(KEY, st, jnp.zeros((3, 2)), p)
        assert term.shape == trunc.shape == () and term.dtype == trunc.dtype == jnp.bool_
        assert int(st.time) == t
        assert bool(trunc) == (t >= 50), t
        assert not bool(term)

    # everyone on its goal: still not terminated by default ...
    on_goal = make_state(np.asarray(g), g)
    _, _, r, term, trunc, info = J_STEP_ENV(KEY, on_goal, jnp.zeros((3, 2)), p)
    assert bool(info["reached"].all()) and not bool(term) and not bool(trunc)
    np.testing.assert_allclose(r, 1.0)
    # ... but terminated with terminate_on_success, and not truncated
    pt = p.replace(terminate_on_success=True)
    _, _, _, term, trunc, _ = J_STEP_ENV(KEY, on_goal, jnp.zeros((3, 2)), pt)
    assert bool(term) and not bool(trunc)
    # not everyone there: no termination; an inactive robot away from its goal does not count
    partly = make_state(np.concatenate([np.zeros((1, 2)), np.asarray(g)[1:]]), g)
    _, _, _, term, _, info = J_STEP_ENV(KEY, partly, jnp.zeros((3, 2)), pt)
    assert not bool(term) and list(np.asarray(info["reached"])) == [False, True, True]
    padded = partly.replace(active=jnp.array([False, True, True]))
    assert bool(J_STEP_ENV(KEY, padded, jnp.zeros((3, 2)), pt)[3])


def test_step_auto_reset_is_the_reset_of_the_split_key():
    """A finished episode continues from exactly ``reset(jax.random.split(key)[1])``; an
    unfinished one is exactly ``step_env``."""
    p = P_PADDED
    _, st = J_RESET(KEY, p)
    for t in range(1, 8):
        if t % 3 == 1:  # three steps before the time limit
            st = st.replace(time=jnp.int32(p.episode_length - 3))
        k = jax.random.fold_in(KEY, t)
        a = jax.random.uniform(k, (p.num_robots, 2), minval=-1, maxval=1)
        o_ref, s_ref, r_ref, _, tr_ref, _ = J_STEP_ENV(k, st, a, p)
        obs, new, r, term, trunc, info = J_STEP(k, st, a, p)
        np.testing.assert_allclose(r, r_ref, atol=1e-6)
        assert bool(trunc) == bool(tr_ref) == (t % 3 == 0) and not bool(term)
        np.testing.assert_allclose(info["final_obs"], o_ref, atol=1e-6)
        assert_trees_equal(info["final_state"], s_ref, atol=1e-6)
        if t % 3:
            assert_trees_equal((obs, new), (o_ref, s_ref), atol=1e-6)
        else:  # a fresh scene of the training distribution
            o_re, s_re = J_RESET(jax.random.split(k)[1], p)
            assert_trees_equal((obs, new), (o_re, s_re), atol=1e-6)
            assert not np.allclose(new.pos, s_ref.pos)
        st = new


@pytest.mark.parametrize("batched", [True, False], ids=["step_batch", "vmap_step"])
def test_batched_auto_reset_only_where_done(batched):
    p = P_PADDED
    b = B
    _, st = reset_batch(KEY, p, b)
    # worlds 0, 2, 5 finish on the next step; the others are mid-episode
    st = st.replace(time=jnp.array([19, 0, 19, 7, 0, 19], jnp.int32))
    ends = np.array([1, 0, 1, 0, 0, 1], bool)
    a = jax.random.uniform(jax.random.key(5), (b, p.num_robots, 2), minval=-1, maxval=1)
    o_ref, s_ref, r_ref, te_ref, tr_ref, i_ref = J_VSTEP_ENV(KEY, st, a, p)
    key = jax.random.key(9)
    if batched:
        obs, new, r, te, tr, info = J_STEP_BATCH(key, st, a, p)
        o_re, s_re = reset_batch(jax.random.split(key)[1], p, b)
    else:
        keys = jax.random.split(key, b)
        obs, new, r, te, tr, info = J_VSTEP(keys, st, a, p)
        fresh = [J_RESET(jax.random.split(k)[1], p) for k in keys]
        o_re, s_re = jax.tree.map(lambda *x: jnp.stack(x), *fresh)
    np.testing.assert_array_equal(tr, ends)
    np.testing.assert_array_equal(tr_ref, ends)
    np.testing.assert_array_equal(te, te_ref)
    np.testing.assert_allclose(r, r_ref, atol=1e-6)
    np.testing.assert_allclose(info["final_obs"], o_ref, atol=1e-6)
    assert_trees_equal(info["final_state"], s_ref, atol=1e-6)
    for name in ("reached", "collisions", "invalid_action"):
        np.testing.assert_array_equal(info[name], i_ref[name])
    pick = lambda tree, m: jax.tree.map(lambda x: np.asarray(x)[m], tree)
    assert_trees_equal(pick((obs, new), ~ends), pick((o_ref, s_ref), ~ends), atol=1e-6)
    assert_trees_equal(pick((obs, new), ends), pick((o_re, s_re), ends), atol=1e-6)
    assert len(np.unique(np.asarray(new.pos)[ends].reshape(3, -1), axis=0)) == 3


class _CountingEnv(MultiRobotEnv):
    """Records, at run time, every world for which a reset was computed."""

    def __init__(self):
        self.calls = []

    def reset(self, key, params):
        out = super().reset(key, params)
        jax.debug.callback(lambda t: self.calls.append(np.size(t)), out[1].time)
        return out


def test_vmap_step_computes_no_reset_on_steps_where_no_world_finished():
    """``vmap(env.step)`` skips the reset entirely while no world finishes (the speed of the
    per-world auto-reset), and computes it when one does."""
    env = _CountingEnv()
    p = P_PADDED
    vstep = jax.jit(jax.vmap(env.step, (0, 0, 0, None)))
    _, st = reset_batch(KEY, p, B)
    st = st.replace(time=jnp.full(B, p.episode_length - 4, jnp.int32))
    a = jnp.zeros((B, p.num_robots, 2))
    keys = jax.random.split(KEY, B)
    for t in range(1, 4):
        _, st, *_ = vstep(keys, st, a, p)
        jax.effects_barrier()
        assert env.calls == [], t
    _, st, _, _, trunc, _ = vstep(keys, st, a, p)  # the 4th step ends every episode
    jax.effects_barrier()
    assert np.asarray(trunc).all() and env.calls and not np.asarray(st.time).any()


def test_only_where_computes_fn_where_pred_and_zeros_elsewhere():
    fn = lambda x: (x * 2.0, x.astype(jnp.int32) + 1)
    x = jnp.arange(4.0) + 1.0
    pred = jnp.array([True, False, True, False])
    out = jax.jit(jax.vmap(lambda p, v: only_where(p, fn, v)))(pred, x)
    np.testing.assert_array_equal(out[0], [2.0, 0.0, 6.0, 0.0])
    np.testing.assert_array_equal(out[1], [2, 0, 4, 0])
    none = jax.jit(jax.vmap(lambda p, v: only_where(p, fn, v)))(jnp.zeros(4, bool), x)
    assert not np.asarray(none[0]).any() and not np.asarray(none[1]).any()
    np.testing.assert_array_equal(only_where(jnp.array(True), fn, jnp.float32(3))[0], 6.0)


def test_step_batch_equals_vmap_step_env_on_non_final_steps():
    p = P_PADDED
    b = B
    _, st = reset_batch(jax.random.key(3), p, b)
    key = jax.random.key(4)
    for _ in range(6):
        key, ka, ks = jax.random.split(key, 3)
        a = jax.random.uniform(ka, (b, p.num_robots, 2), minval=-2, maxval=2)
        ref = J_VSTEP_ENV(ks, st, a, p)
        out = J_STEP_BATCH(ks, st, a, p)
        assert_trees_equal(out[:5], ref[:5], atol=1e-6)
        for name in ref[5]:
            np.testing.assert_allclose(out[5][name], ref[5][name], atol=1e-6)
        st = out[1]
    assert int(st.time[0]) == 6


def test_non_finite_actions_are_zero_and_flagged():
    p = P_PADDED
    s, g = scenarios.crossing()
    pad = lambda a: np.concatenate([np.asarray(a), np.full((2, 2), 0.5)])
    st = make_state(pad(s), pad(g), vel=pad([[0.3, 0.1], [-0.2, 0.4], [0.0, -0.5]]))
    st = st.replace(active=jnp.arange(5) < 3)
    nan = np.nan
    bad = jnp.array([[nan, 0.5], [np.inf, -np.inf], [0.7, -0.2], [nan, 0], [0, 0]], jnp.float32)
    clean = jnp.array([[0, 0], [0, 0], [0.7, -0.2], [0, 0], [0, 0]], jnp.float32)
    o1, s1, r1, _, _, i1 = J_STEP(KEY, st, bad, p)
    o2, s2, r2, _, _, i2 = J_STEP(KEY, st, clean, p)
    np.testing.assert_array_equal(i1["invalid_action"], [True, True, False, False, False])
    assert not np.asarray(i2["invalid_action"]).any()
    for x, y in zip(jax.tree.leaves((o1, s1, r1)), jax.tree.leaves((o2, s2, r2)), strict=True):
        assert np.isfinite(np.asarray(x, np.float64)).all()
        np.testing.assert_array_equal(x, y)
    # batched too
    _, sb = reset_batch(KEY, p, B)
    ab = jnp.full((B, 5, 2), jnp.nan, jnp.float32)
    obs, new, r, *_, info = J_STEP_BATCH(KEY, sb, ab, p)
    np.testing.assert_array_equal(info["invalid_action"], sb.active)
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(r)).all()


# ------------------------------------------------------------------ compilation
def test_stepping_again_compiles_once():
    """Stepping again with new values (state, action, key, team masks, arenas, float params)
    never retraces."""
    p = P_PADDED
    _, st = J_RESET(KEY, p)
    _, sb = reset_batch(KEY, p, B)
    new_floats = p.replace(dt=0.2, r_th=0.1, sensing_radius=0.7, damping=0.5, density_max=2.5)
    n = p.num_robots
    counts, sizes = [], []
    for i, params in enumerate([p, p, new_floats]):
        k = jax.random.key(i)
        a = jax.random.uniform(k, (n, 2))
        _, st, *_ = J_STEP(k, st, a, params)
        _, sb, *_ = J_STEP_BATCH(k, sb, jnp.broadcast_to(a, (B, n, 2)), params)
        st = st.replace(active=jnp.arange(n) < 2 + i, arena=jnp.float32(1.0 + i))
        jax.block_until_ready((st, sb))
        counts.append((TRACES["step"], TRACES["step_batch"]))
        sizes.append((J_STEP._cache_size(), J_STEP_BATCH._cache_size()))
    # the first call may compile (unless an earlier test did); the later ones must not
    assert counts[0] == counts[1] == counts[2], counts
    assert sizes[0] == sizes[1] == sizes[2], sizes
    assert int(st.time) == 3


# ------------------------------------------------------------------ team-size agnostic policy
def test_one_untrained_policy_runs_on_3_6_12_robots_in_their_slots():
    p3 = EnvParams()
    width = obs_dim(p3)
    w = jax.random.normal(jax.random.key(42), (width, 2)) * 0.5

    def policy(obs):  # an untrained linear actor, shared by every robot
        return jnp.tanh(obs @ w)

    bil_n, bil_h = scenarios.scenario_arena("bilateral", 12)
    cases = [
        (scenarios.crossing(), EnvParams(num_robots=3), 1.0),
        (scenarios.crossing(), EnvParams(num_robots=8), 1.0),  # 3 robots in 8 slots
        (scenarios.one_sided(None, 6), EnvParams(num_robots=8), 1.0),  # 6 in 8
        (scenarios.bilateral(None, bil_n), EnvParams(num_robots=12), bil_h),
    ]
    for (s, g), params, half in cases:
        assert obs_dim(params) == width
        obs, st = ENV.reset_to(s, g, params, half)
        rewards = []
        for _ in range(20):
            obs, st, r, *_ = J_STEP_ENV(KEY, st, policy(obs), params)
            rewards.append(r)
        n = params.num_robots
        assert obs.shape == (n, width) and np.shape(rewards) == (20, n)
        assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(rewards)).all()
        np.testing.assert_array_equal(np.asarray(st.active), np.arange(n) < s.shape[0])


# ------------------------------------------------------------------ bad input
def test_wrong_action_shape():
    p = EnvParams()
    _, st = ENV.reset_to(*scenarios.crossing(), p)
    for shape in [(3,), (2, 2), (3, 3), (1, 3, 2)]:
        with pytest.raises(ValueError, match=r"action must have shape \[num_robots=3, 2\]"):
            ENV.step(KEY, st, jnp.zeros(shape), p)
        with pytest.raises(ValueError, match="action must have shape"):
            J_STEP_ENV(KEY, st, jnp.zeros(shape), p)
    sb = jax.tree.map(lambda x: jnp.stack([x] * B), st)
    with pytest.raises(ValueError, match="action must have shape"):
        ENV.step_batch(KEY, sb, jnp.zeros((B, 3, 3)), p)


@pytest.mark.parametrize(
    "kwargs, field, accepted",
    [
        (dict(num_robots=0), "num_robots", ">= 1"),
        (dict(num_robots=-2), "num_robots", ">= 1"),
        (dict(min_team_size=4), "min_team_size", r"in \[0, num_robots=3\]"),
        (dict(min_team_size=-1), "min_team_size", r"in \[0, num_robots=3\]"),
        (dict(num_neighbors=-1), "num_neighbors", ">= 0"),
        (dict(index_slots=-1), "index_slots", ">= 0"),
        (dict(episode_length=0), "episode_length", ">= 1"),
        (dict(time_left_horizon=0), "time_left_horizon", ">= 1"),
        (dict(timeout_penalty=math.nan), "timeout_penalty", "finite"),
        (dict(obs_mode="absolute"), "obs_mode", "one of"),
        (dict(dt=0.0), "dt", "positive and finite"),
        (dict(dt=-0.1), "dt", "positive and finite"),
        (dict(dt=math.nan), "dt", "positive and finite"),
        (dict(dt=math.inf), "dt", "positive and finite"),
        (dict(arena_half_size=0.0), "arena_half_size", "positive and finite"),
        (dict(arena_half_size=math.inf), "arena_half_size", "positive and finite"),
        (dict(goal_radius=-0.1), "goal_radius", "positive and finite"),
        (dict(safe_distance=0.0), "safe_distance", "positive and finite"),
        (dict(safe_distance=math.inf), "safe_distance", "positive and finite"),
        (dict(r_th=0.0), "r_th", "positive and finite"),
        (dict(max_speed=0.0), "max_speed", "positive and finite"),
        (dict(max_accel=-1.0), "max_accel", "positive and finite"),
        (dict(sensing_radius=0.0), "sensing_radius", "positive"),
        (dict(sensing_radius=math.nan), "sensing_radius", "positive"),
        (dict(goal_obs_clip=-1.0), "goal_obs_clip", "positive"),
        (dict(damping=-0.1), "damping", r"in \[0, 1\)"),
        (dict(damping=1.0), "damping", r"in \[0, 1\)"),
        (dict(goal_reward=math.nan), "goal_reward", "finite"),
        (dict(collision_penalty=-math.inf), "collision_penalty", "finite"),
        (dict(density_min=-1.0), "density_min", ">= 0 and finite"),
        (dict(density_max=math.inf), "density_max", ">= 0 and finite"),
        (dict(density_min=1.0), "density_min", "needs density_max > 0"),
        (dict(density_min=3.0, density_max=2.0), "density_min", r"in \(0, density_max=2.0\]"),
        (dict(density_min=0.0, density_max=2.0), "density_min", r"in \(0, density_max=2.0\]"),
        (dict(density_min=1.0, density_max=CAP * 1.2), "density_max", f"at most {CAP:.2f}"),
        (dict(num_robots=13, arena_half_size=0.6), "arena_half_size", "at most 7 fit"),
    ],
)
def test_bad_params_name_the_field_and_the_accepted_range(kwargs, field, accepted):
    p = EnvParams(**kwargs)
    for call in (
        lambda: envs.validate_params(p),
        lambda: ENV.reset(KEY, p),
        lambda: ENV.reset_to(*scenarios.crossing(), p),
    ):
        with pytest.raises(ValueError, match=rf"EnvParams[.:].*{field}\b.*{accepted}"):
            call()


def test_static_bad_params_rejected_under_jit_and_types_checked():
    with pytest.raises(ValueError, match="num_robots"):
        J_RESET(KEY, EnvParams(num_robots=0))
    with pytest.raises(ValueError, match="min_team_size"):
        J_RESET(KEY, EnvParams(num_robots=4, min_team_size=5))
    with pytest.raises(ValueError, match="num_neighbors"):
        J_RESET(KEY, EnvParams(num_neighbors=-1))
    with pytest.raises(TypeError, match="num_robots"):
        ENV.reset(KEY, EnvParams(num_robots=3.0))
    with pytest.raises(TypeError, match="min_team_size"):
        ENV.reset(KEY, EnvParams(min_team_size=1.5))
    with pytest.raises(TypeError, match="EnvParams"):
        envs.validate_params({"num_robots": 3})


def test_params_round_tripped_through_jit_are_accepted():
    """Params returned by a jitted function (or restored from a checkpoint) hold 0-d arrays."""
    p = jax.jit(lambda q: q)(P_PADDED)
    envs.validate_params(p)
    s, g = scenarios.crossing()
    ENV.reset_to(s, g, p)
    ENV.reset_to(s, g, jax.tree.map(np.asarray, EnvParams()))


def test_reset_to_bad_scenes_name_the_field_and_robot():
    p = EnvParams()
    s, g = (np.asarray(a) for a in scenarios.crossing())

    def with_row(a, i, row):
        a = a.copy()
        a[i] = row
        return a

    cases = [
        (with_row(s, 1, [np.nan, 0.0]), g, p, None, r"starts\[1\] is not finite"),
        (s, with_row(g, 2, [0.0, np.inf]), p, None, r"goals\[2\] is not finite"),
        (with_row(s, 0, [1.5, 0.0]), g, p, None, r"starts\[0\].*outside the arena \[-1.0"),
        (s, with_row(g, 2, [0.0, -1.01]), p, None, r"goals\[2\].*outside the arena"),
        (s, g, p, 0.72, r"starts\[2\].*outside the arena \[-0.72"),
        (with_row(s, 2, [0.7, -0.3]), g, p, None, r"starts\[1\] and starts\[2\].*safe_distance"),
        (s, with_row(g, 1, [0.6, 0.4]), p, None, r"goals\[0\] and goals\[1\].*safe_distance"),
        (np.zeros((0, 2)), np.zeros((0, 2)), p, None, r"1 <= n <= num_robots=3"),
        (np.zeros((4, 2)), np.zeros((4, 2)), p, None, r"1 <= n <= num_robots=3"),
        (s, np.zeros((3, 3)), p, None, r"goals must have the shape of starts"),
        (s, g, p, -1.0, r"arena must be a positive finite half-size"),
        (s, g, p, math.nan, r"arena must be a positive finite half-size"),
    ]
    for starts, goals, params, arena, msg in cases:
        with pytest.raises(ValueError, match=msg):
            ENV.reset_to(starts, goals, params, arena)
    # a scene in a larger arena than the default one: accepted when the arena is given
    big = np.asarray(scenarios.one_sided(None, 12)[0])
    with pytest.raises(ValueError, match="outside the arena"):
        ENV.reset_to(big, big[::-1], EnvParams(num_robots=12))
    _, st = ENV.reset_to(big, big[::-1], EnvParams(num_robots=12), 1.5)
    assert float(st.arena) == 1.5
    # a traced arena is not checked against the default one
    jax.jit(lambda h: ENV.reset_to(big, big[::-1], EnvParams(num_robots=12), h))(1.5)


# ------------------------------------------------------------------ the benchmark's baseline
def test_benchmark_numpy_worlds_match_jax():
    """The NumPy baselines of experiments/bench_env.py are this world (so their ratios mean
    something): four worlds stepped side by side with ``envs`` through an auto-reset."""
    from experiments.bench_env import NumpyWorlds

    p = EnvParams()
    worlds = NumpyWorlds(p, num_envs=4, seed=0)
    for x in (worlds.pos, worlds.goal):
        assert min_pair_distance(x).min() >= p.safe_distance and np.abs(x).max() <= 1.0
    pos, goal, _ = _scene_reward_cases()
    scale = jnp.array([1.0, 0.9, 0.8, 1.1])
    st = jax.vmap(lambda o: make_state(np.asarray(pos[:3]) * o, goal[:3], np.full((3, 2), 0.3)))(
        scale
    )
    st = st.replace(time=jnp.full(4, 40, jnp.int32))
    worlds.pos, worlds.vel, worlds.goal = (
        np.asarray(x, np.float64) for x in (st.pos, st.vel, st.goal)
    )
    worlds.t = np.full(4, 40)
    np.testing.assert_allclose(worlds.obs(), J_VIEWS(st, p)[0], atol=1e-5)
    rng = np.random.default_rng(0)
    for _ in range(9):
        a = rng.uniform(-2, 2, (4, 3, 2))
        obs, st, r, *_ = J_VSTEP_ENV(KEY, st, jnp.asarray(a, jnp.float32), p)
        o_np, r_np, term, trunc, _ = worlds.step(a)
        np.testing.assert_allclose(worlds.pos, st.pos, atol=1e-4)
        np.testing.assert_allclose(o_np, obs, atol=1e-4)
        np.testing.assert_allclose(r_np, r, atol=1e-4)
        assert not trunc.any()
        worlds.pos, worlds.vel = (np.asarray(x, np.float64) for x in (st.pos, st.vel))
    _, _, _, trunc, info = worlds.step(np.zeros((4, 3, 2)))
    assert trunc.all() and not worlds.t.any() and "final_obs" in info
    assert min_pair_distance(worlds.pos).min() >= p.safe_distance
    with pytest.raises(ValueError, match="full teams"):
        NumpyWorlds(P_PADDED)
