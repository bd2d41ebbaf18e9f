"""Tests of the multi-robot world (``envs``): API, dynamics, reward, observation, auto-reset, input.

The dynamics, the reward (Eq. (13)) and the observation (Eq. (11)) are checked step by step
against the plain NumPy reference below, written from the task's specification and sharing no
code with ``envs``.
"""

from __future__ import annotations

import collections
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import envs
from envs import EnvParams, EnvState, MultiRobotEnv, obs_dim, obs_layout, scenarios

ENV = MultiRobotEnv()
KEY = jax.random.key(0)
NKEYS = 1000
KEYS = jax.random.split(KEY, NKEYS)  # KEYS[0] is also the key of the single-scene checks

B = 6  # the batch size of every batched test (one compile each)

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
J_RESET_BATCH = jax.jit(ENV.reset_batch, static_argnums=(2,))
J_OBS = jax.jit(ENV.get_obs)
# scenarios.random over a batch of keys: one compile per team size, arena and spacing traced
J_RANDOM = jax.jit(jax.vmap(scenarios.random, (0, None, None, None)), static_argnums=(1,))
J_VOBS = jax.jit(jax.vmap(ENV.get_obs, (0, None)))


def make_state(pos, goal, vel=None, time=0) -> EnvState:
    pos = jnp.asarray(pos, jnp.float32)
    return EnvState(
        pos=pos,
        vel=jnp.zeros_like(pos) if vel is None else jnp.asarray(vel, jnp.float32),
        goal=jnp.asarray(goal, jnp.float32),
        time=jnp.asarray(time, jnp.int32),
    )


def min_pair_distance(x) -> float:
    x = np.asarray(x, np.float64)
    d = np.linalg.norm(x[..., :, None, :] - x[..., None, :, :], axis=-1)
    n = x.shape[-2]
    d[..., np.arange(n), np.arange(n)] = np.inf
    return d.min(axis=(-1, -2))


# ------------------------------------------------------------------ NumPy reference
# Cases of Eq. (13), in the paper's order.
GOAL, COLLISION, MARGIN, PROGRESS = range(4)
TOL = 1e-5  # float32 vs float64: quantities this close to a threshold are not compared


def ref_step(pos, vel, goal, action, p: EnvParams) -> dict:
    """One transition of the specified world, in float64 and plain Python/NumPy."""
    pos, vel, goal, action = (np.array(x, np.float64) for x in (pos, vel, goal, action))
    n = pos.shape[0]
    invalid = np.array([not np.all(np.isfinite(a)) for a in action])
    new_v = np.zeros_like(vel)
    new_p = np.zeros_like(pos)
    unclipped = np.zeros_like(pos)
    speed_capped = np.zeros(n, bool)
    for i in range(n):
        a = np.zeros(2) if invalid[i] else np.clip(action[i], -1.0, 1.0) * p.max_accel
        v = (1.0 - p.damping) * vel[i] + a * p.dt
        s = math.hypot(v[0], v[1])
        if s > p.max_speed:
            v = v * (p.max_speed / s)
            speed_capped[i] = True
        x = pos[i] + v * p.dt
        unclipped[i] = x
        for ax in range(2):
            if abs(x[ax]) > p.arena_half_size:
                x[ax] = math.copysign(p.arena_half_size, x[ax])
                v[ax] = 0.0
        new_p[i], new_v[i] = x, v

    reward = np.zeros(n)
    case = np.zeros(n, int)
    ambiguous = np.zeros(n, bool)
    margin = np.full(n, np.inf)
    d_goal = np.array([math.dist(new_p[i], goal[i]) for i in range(n)])
    for i in range(n):
        others = [math.dist(new_p[i], new_p[j]) for j in range(n) if j != i]
        d = min(others) - p.safe_distance if others else math.inf
        margin[i] = d
        progress = math.dist(pos[i], goal[i]) - d_goal[i]
        if d_goal[i] < p.goal_radius:
            case[i], reward[i] = GOAL, p.goal_reward
        elif d < 0:
            case[i], reward[i] = COLLISION, p.collision_penalty
        elif 0 < d < p.r_th:
            case[i], reward[i] = MARGIN, p.margin_penalty + p.margin_slope * d
        else:
            case[i], reward[i] = PROGRESS, p.progress_scale * progress
        ambiguous[i] = abs(d_goal[i] - p.goal_radius) < TOL or abs(d) < TOL or abs(d - p.r_th) < TOL
    wall_ambiguous = np.abs(np.abs(unclipped) - p.arena_half_size) < TOL
    return {
        "pos": new_p,
        "vel": new_v,
        "reward": reward,
        "case": case,
        "ambiguous": ambiguous,
        "wall_ambiguous": wall_ambiguous,
        "wall": np.abs(unclipped) > p.arena_half_size,
        "speed_capped": speed_capped,
        "reached": d_goal < p.goal_radius,
        "collisions": margin < 0,
        "min_distance": (min(margin) + p.safe_distance) if n > 1 else math.inf,
        "invalid": invalid,
    }


def ref_obs(pos, vel, goal, p: EnvParams) -> tuple[np.ndarray, np.ndarray]:
    """Eq. (11) per robot and a per-robot flag: True where a distance tie makes the order moot."""
    pos, vel, goal = (np.array(x, np.float64) for x in (pos, vel, goal))
    n, k = pos.shape[0], p.num_neighbors
    width = 5 if p.observe_neighbor_velocity else 3
    rows, tie = [], np.zeros(n, bool)
    for i in range(n):
        row = []
        if p.index_slots:
            code = [0.0] * p.index_slots
            code[i % p.index_slots] = 1.0
            row += code
        row += [*vel[i], *pos[i], *(goal[i] - pos[i])]
        others = sorted((math.dist(pos[i], pos[j]), j) for j in range(n) if j != i)
        ds = [d for d, _ in others[: k + 1]]
        tie[i] = any(b - a < TOL for a, b in zip(ds, ds[1:], strict=False)) or any(
            abs(d - p.sensing_radius) < TOL for d in ds
        )
        for s in range(k):
            if s < len(others) and others[s][0] <= p.sensing_radius:
                j = others[s][1]
                row += [*(pos[j] - pos[i])]
                if p.observe_neighbor_velocity:
                    row += [*(vel[j] - vel[i])]
                row += [1.0]
            else:
                row += [0.0] * width
        row.append(p.safe_distance)
        rows.append(row)
    return np.array(rows), tie


def ref_global_state(pos, vel, goal, p: EnvParams) -> np.ndarray:
    parts = [np.ravel(pos), np.ravel(goal)]
    if p.global_state_velocities:
        parts.append(np.ravel(vel))
    return np.concatenate(parts)


# ------------------------------------------------------------------ public names, defaults
def test_public_names_and_defaults():
    for name in ("EnvParams", "EnvState", "MultiRobotEnv", "scenarios"):
        assert hasattr(envs, name)
    for name in ("random", "crossing", "one_sided", "bilateral", "circle_swap"):
        assert callable(getattr(envs.scenarios, name))
    p = EnvParams()
    spec = dict(
        num_robots=3,
        arena_half_size=1.0,
        dt=0.1,
        damping=0.25,
        max_accel=1.0,
        max_speed=1.0,
        goal_radius=0.1,
        safe_distance=0.3,
        r_th=0.2,
        episode_length=50,
        num_neighbors=2,
        sensing_radius=math.inf,
        goal_reward=1.0,
        collision_penalty=-0.35,
        margin_penalty=-0.35,
        margin_slope=0.05,
        terminate_on_success=False,
    )
    for field, value in spec.items():
        assert getattr(p, field) == value, field
    _, state = J_RESET(KEY, p)
    for field in ("pos", "vel", "goal", "time"):
        assert hasattr(state, field)
    assert ENV.num_actions() == 2
    assert ENV.obs_dim(p) == obs_dim(p)


# ------------------------------------------------------------------ scenarios
SCENARIO_CALLS = {
    "crossing": lambda key: scenarios.crossing(key),
    "one_sided": lambda key: scenarios.one_sided(key),
    "bilateral": lambda key: scenarios.bilateral(key),
    "circle_swap": lambda key: scenarios.circle_swap(key),
}


@pytest.mark.parametrize("name", sorted(scenarios.SCENARIOS))
def test_scenario_api_and_reset_to(name):
    fn = scenarios.get(name)
    assert fn is scenarios.SCENARIOS[name]
    n, half = scenarios.scenario_arena(name)
    p = EnvParams(num_robots=n, arena_half_size=half)
    if name == "random":  # vmapped and jitted: row 0 is scenarios.random(KEYS[0])
        starts, goals = (a[0] for a in J_RANDOM(KEYS, n, half, p.safe_distance))
    else:
        starts, goals = fn(KEYS[0])
    for a in (starts, goals):
        assert isinstance(a, jax.Array)
        assert a.shape == (n, 2)
        assert jnp.issubdtype(a.dtype, jnp.floating)
        assert np.isfinite(np.asarray(a)).all()
        assert np.abs(np.asarray(a)).max() <= half
        assert min_pair_distance(a) >= p.safe_distance if n > 1 else True
    if name != "random":  # a pure function of the key, jittable
        s2, g2 = jax.jit(SCENARIO_CALLS[name])(KEYS[0])
        np.testing.assert_allclose(s2, starts, atol=1e-6)
        np.testing.assert_allclose(g2, goals, atol=1e-6)

    # reset_to with the concrete scene: validated while tracing (the arrays are constants), then
    # compiled as one program; the eager call is exercised by the bad-input tests
    obs, state = jax.jit(lambda: ENV.reset_to(starts, goals, p))()
    assert obs.shape == (n, obs_dim(p)) and obs.dtype == jnp.float32
    np.testing.assert_allclose(state.pos, starts, atol=1e-6)
    np.testing.assert_allclose(state.goal, goals, atol=1e-6)
    assert not np.asarray(state.vel).any()
    assert int(state.time) == 0 and state.time.dtype == jnp.int32
    assert state.pos.dtype == jnp.float32 and state.pos.shape == (n, 2)


@pytest.mark.parametrize(
    "fn, n",
    [
        (lambda key, j: scenarios.crossing(key, jitter=j), 3),
        (lambda key, j: scenarios.one_sided(key, num_robots=6, jitter=j), 6),
        (lambda key, j: scenarios.bilateral(key, num_robots=12, jitter=j), 12),
        (lambda key, j: scenarios.circle_swap(key, num_robots=7, jitter=j), 7),
        (lambda key, j: scenarios.circle_swap(key, num_robots=12, jitter=j), 12),
    ],
)
def test_fixed_scenarios_sizes_and_jitter(fn, n):
    s0, g0 = fn(None, 0.0)
    assert s0.shape == g0.shape == (n, 2)
    sa, ga = fn(jax.random.key(1), 0.02)
    sb, gb = fn(jax.random.key(1), 0.02)
    sc, _ = fn(jax.random.key(2), 0.02)
    np.testing.assert_array_equal(sa, sb)
    np.testing.assert_array_equal(ga, gb)
    assert not np.allclose(sa, sc)
    assert np.abs(np.asarray(sa) - np.asarray(s0)).max() <= 0.02 + 1e-6
    assert np.abs(np.asarray(ga) - np.asarray(g0)).max() <= 0.02 + 1e-6


def test_circle_swap_is_antipodal_and_crossing_paths_cross():
    s, g = scenarios.circle_swap(None, num_robots=5, radius=0.7)
    np.testing.assert_allclose(g, -s, atol=1e-6)
    np.testing.assert_allclose(np.linalg.norm(s, axis=1), 0.7, atol=1e-6)
    s, g = scenarios.bilateral(None, num_robots=12)
    np.testing.assert_allclose(g[:, 0], -s[:, 0], atol=1e-6)
    np.testing.assert_allclose(g[:, 1], s[:, 1], atol=1e-6)
    # crossing: every pair of straight paths intersects
    s, g = (np.asarray(a, np.float64) for a in scenarios.crossing())
    for i in range(3):
        for j in range(i + 1, 3):
            m = np.stack([g[i] - s[i], -(g[j] - s[j])], axis=1)
            t = np.linalg.solve(m, s[j] - s[i])
            assert np.all((t > 0) & (t < 1)), (i, j)


@pytest.mark.parametrize("n", [3, 6, 12])
def test_random_scenario_separated_over_many_keys(n):
    starts, goals = J_RANDOM(KEYS, n, 1.0, 0.3)
    assert starts.shape == goals.shape == (NKEYS, n, 2)
    for a in (starts, goals):
        assert np.abs(np.asarray(a)).max() <= 1.0
        assert min_pair_distance(a).min() >= 0.3
    # every key gives a different scene
    assert len(np.unique(np.asarray(starts).reshape(NKEYS, -1), axis=0)) == NKEYS


@pytest.mark.parametrize("n, half", [(12, 0.8), (3, 0.3)])
def test_reset_separates_robots_whenever_params_are_accepted(n, half):
    """If ``validate_params`` accepts a team in an arena, ``reset`` must keep robots apart.

    ``reset`` draws ``scenarios.random(key, num_robots, arena_half_size, safe_distance)``.
    """
    p = EnvParams(num_robots=n, arena_half_size=half)
    try:
        envs.validate_params(p)
    except ValueError:
        return  # rejected up front: the contract holds
    starts, goals = J_RANDOM(KEYS, n, half, p.safe_distance)
    bad = (min_pair_distance(starts) < p.safe_distance) | (
        min_pair_distance(goals) < p.safe_distance
    )
    assert not bad.any(), (
        f"{bad.mean():.1%} of {NKEYS} scenes have robots closer than safe_distance"
    )


def test_unknown_scenario_lists_valid_names():
    with pytest.raises(ValueError, match="unknown scenario 'nope'") as err:
        scenarios.get("nope")
    for name in ("random", "crossing", "one_sided", "bilateral", "circle_swap"):
        assert name in str(err.value)
    with pytest.raises(ValueError, match="nope"):
        scenarios.scenario_arena("nope")
    with pytest.raises(ValueError, match="num_robots"):
        scenarios.bilateral(None, num_robots=5)


# ------------------------------------------------------------------ jit, vmap, determinism
def _rollout(seed, params, state, steps, batched):
    """``steps`` jitted, vmapped steps with random actions (5% NaN); stacked outputs."""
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
        outs.append((obs, reward, term, trunc, info, state.pos))
    return jax.tree.map(lambda *x: np.stack(x), *outs)


@pytest.mark.parametrize("batched", [False, True], ids=["vmap_step", "step_batch"])
def test_shapes_and_finiteness_under_jit_and_vmap(batched):
    p = EnvParams(episode_length=20)
    b, t, n, d = B, 45, p.num_robots, obs_dim(p)
    _, st = J_RESET_BATCH(KEY, p, b)
    obs, reward, term, trunc, info, pos = _rollout(0, p, st, t, batched)
    assert obs.shape == (t, b, n, d) and obs.dtype == jnp.float32
    assert reward.shape == (t, b, n) and reward.dtype == jnp.float32
    assert term.shape == trunc.shape == (t, b) and term.dtype == trunc.dtype == jnp.bool_
    for name in ("reached", "collisions", "invalid_action"):
        assert info[name].shape == (t, b, n) and info[name].dtype == jnp.bool_, name
    assert info["min_distance"].shape == (t, b)
    assert info["final_obs"].shape == (t, b, n, d)
    for a in (obs, reward, info["min_distance"], info["final_obs"], pos):
        assert np.isfinite(np.asarray(a)).all()
    assert np.asarray(info["invalid_action"]).any()  # NaN actions were injected and flagged
    assert np.abs(np.asarray(pos)).max() <= p.arena_half_size
    # time-limit truncation at steps 20 and 40, every world
    np.testing.assert_array_equal(
        np.asarray(trunc).all(axis=1), np.isin(np.arange(1, t + 1), [20, 40])
    )
    assert not np.asarray(trunc)[~np.isin(np.arange(1, t + 1), [20, 40])].any()
    assert not np.asarray(term).any()


def test_same_key_same_rollout_different_keys_different_scenes():
    p = EnvParams(episode_length=10)
    _, st = J_RESET_BATCH(KEY, p, B)
    _, st1 = J_RESET_BATCH(jax.random.key(1), p, B)
    a = _rollout(0, p, st, 30, True)
    b = _rollout(0, p, st, 30, True)
    c = _rollout(1, p, st1, 30, True)
    for x, y in zip(jax.tree.leaves(a), jax.tree.leaves(b), strict=True):
        np.testing.assert_array_equal(x, y)
    assert not np.allclose(a[-1], c[-1])
    # reset: same key same scene, different keys different scenes
    _, s1 = J_RESET(KEY, p)
    _, s2 = J_RESET(KEY, p)
    _, s3 = J_RESET(jax.random.key(1), p)
    np.testing.assert_array_equal(s1.pos, s2.pos)
    np.testing.assert_array_equal(s1.goal, s2.goal)
    assert not np.allclose(s1.pos, s3.pos) and not np.allclose(s1.goal, s3.goal)
    _, sb = J_RESET_BATCH(KEY, p, B)
    assert len(np.unique(np.asarray(sb.pos).reshape(B, -1), axis=0)) == B
    # the random scenario itself (all 1000 scenes distinct: test_random_scenario_separated...)
    x1, _ = J_RANDOM(KEYS, 3, 1.0, 0.3)
    x2, _ = J_RANDOM(KEYS, 3, 1.0, 0.3)
    np.testing.assert_array_equal(x1, x2)


# ------------------------------------------------------------------ dynamics and reward
def _scene_reward_cases():
    """Four robots, all at rest: 0 sits on its goal with 1 colliding with it (case order: goal
    wins over collision), 2 is inside 1's safety margin only, 3 is far away (progress)."""
    pos = [[0.0, 0.0], [0.2, 0.0], [0.2, 0.42], [-0.8, -0.8]]
    goal = [[0.0, 0.0], [0.9, 0.9], [0.2, -0.9], [0.8, -0.8]]
    return pos, goal


def _check_rollout(p, state, policy, steps, key, counts, use_step=True):
    """Steps the JAX world and the NumPy reference side by side, feeding the JAX state back."""
    n = p.num_robots
    for t in range(steps):
        key, ka, ks = jax.random.split(key, 3)
        action = policy(t, np.asarray(state.pos), np.asarray(state.goal), ka)
        ref = ref_step(state.pos, state.vel, state.goal, action, p)
        fn = J_STEP if use_step else J_STEP_ENV
        obs, new, reward, term, trunc, info = fn(ks, state, jnp.asarray(action, jnp.float32), p)
        done = bool(term) or bool(trunc)
        after = info["final_state"] if use_step else new
        final_obs = info["final_obs"] if use_step else obs
        assert int(after.time) == int(state.time) + 1

        ok = ~ref["wall_ambiguous"]
        np.testing.assert_allclose(np.asarray(after.pos)[ok], ref["pos"][ok], atol=1e-5)
        np.testing.assert_allclose(np.asarray(after.vel)[ok], ref["vel"][ok], atol=1e-5)
        np.testing.assert_array_equal(np.asarray(after.goal), np.asarray(state.goal))
        sure = ~ref["ambiguous"]
        np.testing.assert_allclose(np.asarray(reward)[sure], ref["reward"][sure], atol=2e-5)
        np.testing.assert_array_equal(np.asarray(info["reached"])[sure], ref["reached"][sure])
        np.testing.assert_array_equal(np.asarray(info["collisions"])[sure], ref["collisions"][sure])
        np.testing.assert_array_equal(np.asarray(info["invalid_action"]), ref["invalid"])
        if n > 1:
            np.testing.assert_allclose(float(info["min_distance"]), ref["min_distance"], atol=1e-5)
        # observation of the new state (before any reset)
        want, tie = ref_obs(after.pos, after.vel, after.goal, p)
        np.testing.assert_allclose(np.asarray(final_obs)[~tie], want[~tie], atol=1e-5)
        assert bool(trunc) == (int(after.time) >= p.episode_length)
        assert not bool(term)

        for c in range(4):
            counts["case"][c] += int(((ref["case"] == c) & sure).sum())
        counts["wall"] += int((ref["wall"] & ok).sum())
        counts["speed"] += int(ref["speed_capped"].sum())
        counts["invalid"] += int(ref["invalid"].sum())
        counts["resets"] += int(done)
        if use_step and done:
            assert int(new.time) == 0 and not np.asarray(new.vel).any()
            np.testing.assert_allclose(obs, J_OBS(new, p), atol=1e-6)
        state = new
    return state


def test_dynamics_and_reward_match_numpy_reference():
    counts = {"case": [0, 0, 0, 0], "wall": 0, "speed": 0, "invalid": 0, "resets": 0}

    def random_policy(t, pos, goal, key):
        a = np.array(jax.random.uniform(key, pos.shape, minval=-2.5, maxval=2.5))
        if t % 7 == 3:
            a[t % len(a)] = [np.nan, 0.3] if t % 2 else [np.inf, -np.inf]
        return a

    def seek_policy(t, pos, goal, key):
        noise = np.asarray(jax.random.normal(key, pos.shape)) * 0.3
        return 4.0 * (goal - pos) + noise

    # 1. random scenes, random actions, three episodes with auto-reset (default params)
    p = EnvParams(episode_length=30)
    _, st = J_RESET(jax.random.key(11), p)
    _check_rollout(p, st, random_policy, 90, jax.random.key(12), counts)
    assert counts["resets"] == 3

    # 2. crowded swap: six robots drive through each other, collide, then reach their goals
    p6 = EnvParams(num_robots=6, episode_length=200)
    s, g = scenarios.circle_swap(jax.random.key(3), num_robots=6, radius=0.55, jitter=0.03)
    _check_rollout(p6, make_state(s, g), seek_policy, 60, jax.random.key(13), counts, False)

    # 3. walls: every robot pushes outwards (and into a corner) at full thrust
    pw = EnvParams(episode_length=200)
    s = [[0.93, 0.0], [-0.9, 0.93], [0.2, -0.94]]
    g = [[0.0, 0.5], [0.5, 0.0], [-0.5, 0.0]]
    push = np.array([[1.0, 0.2], [-1.0, 1.0], [0.3, -1.0]]) * 2.0

    def wall_policy(t, pos, goal, key):
        return push if t < 12 else random_policy(t, pos, goal, key)

    _check_rollout(pw, make_state(s, g), wall_policy, 25, jax.random.key(14), counts, False)

    # 4. every reward case at once, under non-default parameters
    pc = EnvParams(
        num_robots=4,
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
        episode_length=200,
    )
    pos, goal = _scene_reward_cases()
    ref = ref_step(pos, np.zeros((4, 2)), goal, np.zeros((4, 2)), pc)
    assert list(ref["case"]) == [GOAL, COLLISION, MARGIN, PROGRESS]
    _, _, reward, *_ = J_STEP_ENV(KEY, make_state(pos, goal), jnp.zeros((4, 2)), pc)
    d_margin = 0.42 - pc.safe_distance
    np.testing.assert_allclose(
        reward, [2.0, -0.5, -0.3 + 0.1 * d_margin, 0.0], atol=1e-5
    )  # robot 3 at rest: no progress
    thrust = np.array([[1.0, 1.0], [1.0, -1.0], [-1.0, 1.0], [1.0, 1.0]]) * 2.0

    def thrust_policy(t, pos, goal, key):  # full thrust: reaches the speed cap
        return thrust if t < 12 else random_policy(t, pos, goal, key)

    _check_rollout(pc, make_state(pos, goal), thrust_policy, 40, jax.random.key(15), counts, False)

    assert min(counts["case"]) >= 3, counts
    assert counts["wall"] >= 5 and counts["speed"] >= 5 and counts["invalid"] >= 5, counts


def test_reward_cases_one_by_one():
    """Each case of Eq. (13) with hand-computed values, default parameters, robots at rest."""
    p = EnvParams(num_robots=2)
    zero = jnp.zeros((2, 2))

    def rew(pos, goal, vel=None):
        return np.asarray(J_STEP_ENV(KEY, make_state(pos, goal, vel), zero, p)[2])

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
    # collision is evaluated on the new state: approaching robots that end up 0.29 apart
    vel = [[0.2, 0.0], [-0.2, 0.0]]
    r = rew([[-0.1525, 0.0], [0.1525, 0.0]], far_goal, vel)  # new gap 0.305 - 2*0.015 = 0.275
    np.testing.assert_allclose(r, [-0.35, -0.35], atol=1e-6)


def test_collision_first_case_order():
    """With goal_first=False a robot on its goal that is hit pays the collision penalty."""
    p = EnvParams(
        num_robots=2,
        goal_first=False,
        collision_penalty=-2.0,
        margin_penalty=-0.2,
        margin_slope=1.0,
    )
    state = make_state([[0, 0], [0.25, 0]], [[0.05, 0], [0.9, 0.9]])
    r = np.asarray(J_STEP_ENV(KEY, state, jnp.zeros((2, 2)), p)[2])
    np.testing.assert_allclose(r, [-2.0, -2.0], atol=1e-6)
    state = make_state([[0, 0], [0.38, 0]], [[0.05, 0], [0.9, 0.9]])  # on goal, in the margin
    r = np.asarray(J_STEP_ENV(KEY, state, jnp.zeros((2, 2)), p)[2])
    np.testing.assert_allclose(r, [1.0, -0.2 + 0.08], atol=1e-6)


# ------------------------------------------------------------------ observation, global state
OBS_CONFIGS = [
    EnvParams(),
    EnvParams(num_robots=6, num_neighbors=3, sensing_radius=0.8, observe_neighbor_velocity=True),
    EnvParams(num_robots=6, num_neighbors=2, index_slots=4, global_state_velocities=True),
    EnvParams(num_robots=2, num_neighbors=3),
    EnvParams(num_robots=1, num_neighbors=2),
    EnvParams(num_robots=12, num_neighbors=0, index_slots=0),
    EnvParams(num_robots=12, num_neighbors=4, sensing_radius=0.5, safe_distance=0.25),
]


@pytest.mark.parametrize("p", OBS_CONFIGS, ids=lambda p: f"n{p.num_robots}k{p.num_neighbors}")
def test_observation_layout_matches_numpy(p):
    n, k = p.num_robots, p.num_neighbors
    width = 5 if p.observe_neighbor_velocity else 3
    d = obs_dim(p)
    assert d == p.index_slots + 6 + k * width + 1
    lay = obs_layout(p)
    order = ["index", "vel", "pos", "goal_rel", "neighbors", "r_safe"]
    assert list(lay) == order
    cursor = 0
    for name in order:
        assert lay[name].start == cursor, name
        cursor = lay[name].stop
    assert cursor == d

    kp, kv, kg = jax.random.split(jax.random.key(n * 10 + k), 3)
    b = 32
    pos = jax.random.uniform(kp, (b, n, 2), minval=-1.0, maxval=1.0)
    vel = jax.random.uniform(kv, (b, n, 2), minval=-1.0, maxval=1.0)
    goal = jax.random.uniform(kg, (b, n, 2), minval=-1.0, maxval=1.0)
    st = EnvState(pos=pos, vel=vel, goal=goal, time=jnp.zeros((b,), jnp.int32))
    obs = np.asarray(J_VOBS(st, p))
    gs = np.asarray(jax.vmap(ENV.global_state, (0, None))(st, p))
    assert obs.shape == (b, n, d) and gs.shape == (b, ENV.global_state_dim(p))
    compared = 0
    for i in range(b):
        want, tie = ref_obs(pos[i], vel[i], goal[i], p)
        np.testing.assert_allclose(obs[i][~tie], want[~tie], atol=1e-6)
        compared += int((~tie).sum())
        np.testing.assert_allclose(gs[i], ref_global_state(pos[i], vel[i], goal[i], p), atol=0)
    assert compared >= b * n * 0.9
    # the named slices read what they say
    np.testing.assert_allclose(obs[..., lay["vel"]], vel, atol=0)
    np.testing.assert_allclose(obs[..., lay["pos"]], pos, atol=0)
    np.testing.assert_allclose(obs[..., lay["goal_rel"]], goal - pos, atol=1e-6)
    np.testing.assert_allclose(obs[..., lay["r_safe"]], p.safe_distance, atol=1e-7)
    if p.index_slots:
        np.testing.assert_array_equal(
            obs[0][:, lay["index"]].argmax(-1), np.arange(n) % p.index_slots
        )
    nb = obs[..., lay["neighbors"]].reshape(b, n, k, width)
    if k > n - 1:  # padding slots are zero and masked
        assert not nb[:, :, n - 1 :].any()
    if k and n > 1:
        mask = nb[..., -1]
        assert set(np.unique(mask)) <= {0.0, 1.0}
        assert not nb[mask == 0].any()  # masked slots are all zero
        if math.isfinite(p.sensing_radius):
            assert (mask[:, :, : min(k, n - 1)] == 0).any()  # some neighbour was out of range
        dist = np.linalg.norm(nb[..., :2], axis=-1)
        vis = mask == 1
        assert (dist[vis] <= p.sensing_radius + 1e-6).all()
        assert (np.diff(mask, axis=-1) <= 0).all()  # visible slots first
        both = vis[..., 1:] & vis[..., :-1]
        assert (np.diff(dist, axis=-1)[both] >= -1e-6).all()  # nearest first


def test_global_state_layout():
    p = EnvParams()
    s, g = scenarios.crossing()
    _, st = ENV.reset_to(s, g, p)
    st = st.replace(vel=jnp.full((3, 2), 0.5))
    gs = ENV.global_state(st, p)
    assert gs.shape == (12,) == (ENV.global_state_dim(p),)
    np.testing.assert_allclose(gs, np.concatenate([np.ravel(s), np.ravel(g)]), atol=1e-7)
    pv = p.replace(global_state_velocities=True)
    gv = jax.jit(ENV.global_state)(st, pv)
    assert gv.shape == (18,) == (ENV.global_state_dim(pv),)
    np.testing.assert_allclose(gv[12:], 0.5)


# ------------------------------------------------------------------ the six-value step
def test_truncation_and_termination():
    p = EnvParams(episode_length=5)
    s, g = scenarios.crossing()
    _, st = ENV.reset_to(s, g, p)
    for t in range(1, 6):
        _, st, _, term, trunc, _ = J_STEP_ENV(KEY, st, jnp.zeros((3, 2)), p)
        assert term.shape == trunc.shape == () and term.dtype == trunc.dtype == jnp.bool_
        assert int(st.time) == t
        assert bool(trunc) == (t == 5), t
        assert not bool(term)

    # everyone on its goal: still not terminated by default ...
    s, g = scenarios.crossing()
    on_goal = make_state(g, g)
    _, _, r, term, trunc, info = J_STEP_ENV(KEY, on_goal, jnp.zeros((3, 2)), p)
    assert bool(info["reached"].all()) and not bool(term) and not bool(trunc)
    np.testing.assert_allclose(r, 1.0)
    # ... but terminated with terminate_on_success, and not truncated
    pt = p.replace(terminate_on_success=True)
    _, _, _, term, trunc, _ = J_STEP_ENV(KEY, on_goal, jnp.zeros((3, 2)), pt)
    assert bool(term) and not bool(trunc)
    # not everyone there: no termination
    partly = make_state(np.concatenate([np.zeros((1, 2)), np.asarray(g)[1:]]), g)
    _, _, _, term, _, info = J_STEP_ENV(KEY, partly, jnp.zeros((3, 2)), pt)
    assert not bool(term) and list(np.asarray(info["reached"])) == [False, True, True]


def test_step_auto_reset():
    p = EnvParams(episode_length=3)
    _, st = J_RESET(KEY, p)
    for t in range(1, 8):
        k = jax.random.fold_in(KEY, t)
        a = jax.random.uniform(k, (3, 2), minval=-1, maxval=1)
        o_ref, s_ref, r_ref, _, tr_ref, _ = J_STEP_ENV(k, st, a, p)
        obs, new, r, term, trunc, info = J_STEP(k, st, a, p)
        np.testing.assert_allclose(r, r_ref, atol=1e-6)
        assert bool(trunc) == bool(tr_ref) == (t % 3 == 0) and not bool(term)
        np.testing.assert_allclose(info["final_obs"], o_ref, atol=1e-6)
        np.testing.assert_allclose(info["final_state"].pos, s_ref.pos, atol=1e-6)
        if t % 3:
            for x, y in zip(jax.tree.leaves(new), jax.tree.leaves(s_ref), strict=True):
                np.testing.assert_allclose(x, y, atol=1e-6)
            np.testing.assert_allclose(obs, o_ref, atol=1e-6)
        else:  # a fresh scene
            assert int(new.time) == 0 and not np.asarray(new.vel).any()
            assert not np.allclose(new.pos, s_ref.pos) and not np.allclose(new.goal, st.goal)
            assert min_pair_distance(new.pos) >= p.safe_distance
            assert min_pair_distance(new.goal) >= p.safe_distance
            assert np.abs(np.asarray(new.pos)).max() <= p.arena_half_size
            np.testing.assert_allclose(obs, J_OBS(new, p), atol=1e-6)
            assert not np.allclose(obs, o_ref)
        st = new


@pytest.mark.parametrize("batched", [True, False], ids=["step_batch", "vmap_step"])
def test_batched_auto_reset_only_where_done(batched):
    p = EnvParams(episode_length=3)
    b = B
    _, st = J_RESET_BATCH(KEY, p, b)
    # worlds 0, 2, 5 finish on the next step; the others are mid-episode
    st = st.replace(time=jnp.array([2, 0, 2, 1, 0, 2], jnp.int32))
    ends = np.array([1, 0, 1, 0, 0, 1], bool)
    a = jax.random.uniform(jax.random.key(5), (b, 3, 2), minval=-1, maxval=1)
    o_ref, s_ref, r_ref, te_ref, tr_ref, i_ref = J_VSTEP_ENV(KEY, st, a, p)
    if batched:
        obs, new, r, te, tr, info = J_STEP_BATCH(jax.random.key(9), st, a, p)
    else:
        obs, new, r, te, tr, info = J_VSTEP(jax.random.split(jax.random.key(9), b), st, a, p)
    np.testing.assert_array_equal(tr, ends)
    np.testing.assert_array_equal(tr_ref, ends)
    np.testing.assert_array_equal(te, te_ref)
    np.testing.assert_allclose(r, r_ref, atol=1e-6)
    np.testing.assert_allclose(info["final_obs"], o_ref, atol=1e-6)
    for name in ("reached", "collisions", "invalid_action"):
        np.testing.assert_array_equal(info[name], i_ref[name])
    keep = ~ends
    for x, y in zip(jax.tree.leaves(new), jax.tree.leaves(s_ref), strict=True):
        np.testing.assert_allclose(np.asarray(x)[keep], np.asarray(y)[keep], atol=1e-6)
    np.testing.assert_allclose(np.asarray(obs)[keep], np.asarray(o_ref)[keep], atol=1e-6)
    np.testing.assert_array_equal(np.asarray(new.time)[ends], 0)
    assert not np.asarray(new.vel)[ends].any()
    assert not np.isclose(np.asarray(new.goal)[ends], np.asarray(st.goal)[ends]).all(-1).any()
    assert min_pair_distance(np.asarray(new.pos)[ends]).min() >= p.safe_distance
    np.testing.assert_allclose(obs, J_VOBS(new, p), atol=1e-6)
    # distinct fresh scenes per world
    assert len(np.unique(np.asarray(new.pos)[ends].reshape(3, -1), axis=0)) == 3


def test_step_batch_equals_vmap_step_env_on_non_final_steps():
    p = EnvParams(episode_length=50)
    b = B
    _, st = J_RESET_BATCH(jax.random.key(3), p, b)
    key = jax.random.key(4)
    for _ in range(6):
        key, ka, ks = jax.random.split(key, 3)
        a = jax.random.uniform(ka, (b, 3, 2), minval=-2, maxval=2)
        ref = J_VSTEP_ENV(ks, st, a, p)
        out = J_STEP_BATCH(ks, st, a, p)
        for x, y in zip(jax.tree.leaves(out[:5]), jax.tree.leaves(ref[:5]), strict=True):
            np.testing.assert_allclose(x, y, atol=1e-6)
        for name in ref[5]:
            np.testing.assert_allclose(out[5][name], ref[5][name], atol=1e-6)
        st = out[1]
    assert int(st.time[0]) == 6


def test_non_finite_actions_are_zero_and_flagged():
    p = EnvParams()
    s, g = scenarios.crossing()
    st = make_state(s, g, vel=[[0.3, 0.1], [-0.2, 0.4], [0.0, -0.5]])
    bad = jnp.array([[jnp.nan, 0.5], [jnp.inf, -jnp.inf], [0.7, -0.2]], jnp.float32)
    clean = jnp.array([[0.0, 0.0], [0.0, 0.0], [0.7, -0.2]], jnp.float32)
    o1, s1, r1, _, _, i1 = J_STEP(KEY, st, bad, p)
    o2, s2, r2, _, _, i2 = J_STEP(KEY, st, clean, p)
    np.testing.assert_array_equal(i1["invalid_action"], [True, True, False])
    np.testing.assert_array_equal(i2["invalid_action"], [False, False, False])
    for x, y in zip(jax.tree.leaves((o1, s1, r1)), jax.tree.leaves((o2, s2, r2)), strict=True):
        assert np.isfinite(np.asarray(x, np.float64)).all()
        np.testing.assert_array_equal(x, y)
    # batched too
    _, sb = J_RESET_BATCH(KEY, p, B)
    ab = jnp.full((B, 3, 2), jnp.nan, jnp.float32)
    obs, new, r, *_, info = J_STEP_BATCH(KEY, sb, ab, p)
    assert np.asarray(info["invalid_action"]).all()
    assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(r)).all()


# ------------------------------------------------------------------ compilation
def test_stepping_twice_compiles_once():
    """Stepping again with new values (state, action, key, float params) never retraces."""
    p = EnvParams()
    _, st = J_RESET(KEY, p)
    _, sb = J_RESET_BATCH(KEY, p, B)
    new_floats = p.replace(dt=0.2, r_th=0.1, sensing_radius=0.7, damping=0.5)
    counts, sizes = [], []
    for i, params in enumerate([p, p, new_floats]):
        k = jax.random.key(i)
        a = jax.random.uniform(k, (3, 2))
        _, st, *_ = J_STEP(k, st, a, params)
        _, sb, *_ = J_STEP_BATCH(k, sb, jnp.broadcast_to(a, (B, 3, 2)), params)
        jax.block_until_ready((st, sb))
        counts.append((TRACES["step"], TRACES["step_batch"]))
        sizes.append((J_STEP._cache_size(), J_STEP_BATCH._cache_size()))
    # the first call may compile (unless an earlier test did); the later ones must not
    assert counts[0] == counts[1] == counts[2], counts
    assert sizes[0] == sizes[1] == sizes[2], sizes
    assert int(st.time) == 3


# ------------------------------------------------------------------ team-size agnostic policy
def test_untrained_policy_runs_on_3_6_12_robots():
    p3 = EnvParams()
    width = obs_dim(p3)
    w = jax.random.normal(jax.random.key(42), (width, 2)) * 0.5

    def policy(obs):  # an untrained linear actor, shared by every robot
        return jnp.tanh(obs @ w)

    cases = [
        (scenarios.crossing(), EnvParams(num_robots=3)),
        (scenarios.one_sided(None, 6), EnvParams(num_robots=6)),
        (scenarios.bilateral(None, 12), EnvParams(num_robots=12, arena_half_size=0.8)),
        (tuple(a[0] for a in J_RANDOM(KEYS, 12, 1.0, 0.3)), EnvParams(num_robots=12)),
    ]
    for (s, g), params in cases:
        n = params.num_robots
        assert obs_dim(params) == width
        st = make_state(s, g)
        obs = J_OBS(st, params)
        rewards = []
        for _ in range(20):
            obs, st, r, *_ = J_STEP_ENV(KEY, st, policy(obs), params)
            rewards.append(r)
        assert obs.shape == (n, width) and np.shape(rewards) == (20, n)
        assert np.isfinite(np.asarray(obs)).all() and np.isfinite(np.asarray(rewards)).all()
        # index code of robot i is that of trained actor i mod 3
        np.testing.assert_array_equal(
            np.asarray(obs[:, obs_layout(params)["index"]]).argmax(-1), np.arange(n) % 3
        )


# ------------------------------------------------------------------ bad input
def test_wrong_action_shape():
    p = EnvParams()
    _, st = J_RESET(KEY, p)
    for shape in [(3,), (2, 2), (3, 3), (1, 3, 2)]:
        with pytest.raises(ValueError, match=r"action must have shape \[num_robots=3, 2\]"):
            ENV.step(KEY, st, jnp.zeros(shape), p)
        with pytest.raises(ValueError, match="action must have shape"):
            J_STEP_ENV(KEY, st, jnp.zeros(shape), p)
    _, sb = J_RESET_BATCH(KEY, p, B)
    with pytest.raises(ValueError, match="action must have shape"):
        ENV.step_batch(KEY, sb, jnp.zeros((B, 3, 3)), p)


@pytest.mark.parametrize(
    "field, value",
    [
        ("num_robots", 0),
        ("num_robots", -2),
        ("num_neighbors", -1),
        ("episode_length", 0),
        ("dt", 0.0),
        ("dt", -0.1),
        ("dt", math.nan),
        ("arena_half_size", 0.0),
        ("arena_half_size", math.inf),
        ("goal_radius", 0.0),
        ("goal_radius", -0.1),
        ("safe_distance", 0.0),
        ("safe_distance", -0.3),
        ("r_th", 0.0),
        ("sensing_radius", 0.0),
        ("sensing_radius", -1.0),
        ("max_speed", 0.0),
        ("max_accel", -1.0),
        ("damping", -0.1),
        ("damping", 1.0),
        ("damping", 1.5),
    ],
)
def test_bad_params_name_the_field(field, value):
    p = EnvParams(**{field: value})
    with pytest.raises(ValueError, match=rf"EnvParams\.{field}\b"):
        envs.validate_params(p)
    with pytest.raises(ValueError, match=rf"EnvParams\.{field}\b"):
        ENV.reset(KEY, p)
    s, g = scenarios.crossing()
    with pytest.raises(ValueError, match=field):
        ENV.reset_to(s, g, p)


@pytest.mark.parametrize("field", ["dt", "goal_radius", "safe_distance", "r_th", "max_accel"])
def test_infinite_params_rejected(field):
    """Only ``sensing_radius`` means something when infinite ("unlimited")."""
    with pytest.raises(ValueError, match=rf"EnvParams\.{field}\b"):
        envs.validate_params(EnvParams(**{field: math.inf}))


def test_static_bad_params_rejected_under_jit():
    with pytest.raises(ValueError, match="num_robots"):
        J_RESET(KEY, EnvParams(num_robots=0))
    with pytest.raises(ValueError, match="num_neighbors"):
        J_RESET(KEY, EnvParams(num_neighbors=-1))
    with pytest.raises(TypeError, match="num_robots"):
        ENV.reset(KEY, EnvParams(num_robots=3.0))
    with pytest.raises(TypeError, match="EnvParams"):
        envs.validate_params({"num_robots": 3})


def test_arena_too_small():
    for n, half in [(12, 0.2), (40, 1.0), (3, 0.05)]:
        p = EnvParams(num_robots=n, arena_half_size=half)
        with pytest.raises(ValueError, match="arena_half_size.*too small"):
            envs.validate_params(p)
        with pytest.raises(ValueError, match="too small"):
            ENV.reset(KEY, p)
    envs.validate_params(EnvParams(num_robots=12, arena_half_size=0.8))  # bilateral fits


def test_params_round_tripped_through_jit_are_accepted():
    """Params returned by a jitted function (or restored from a checkpoint) hold 0-d arrays."""
    p = jax.jit(lambda q: q)(EnvParams(episode_length=7))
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
        (with_row(s, 1, [np.nan, 0.0]), g, r"starts\[1\] is not finite"),
        (s, with_row(g, 2, [0.0, np.inf]), r"goals\[2\] is not finite"),
        (with_row(s, 0, [1.5, 0.0]), g, r"starts\[0\].*outside the arena"),
        (s, with_row(g, 2, [0.0, -1.01]), r"goals\[2\].*outside the arena"),
        (with_row(s, 2, [0.7, -0.3]), g, r"starts\[1\] and starts\[2\].*safe_distance"),
        (s, with_row(g, 1, [0.6, 0.4]), r"goals\[0\] and goals\[1\].*safe_distance"),
        (s[:2], g, r"starts must have shape \[num_robots=3, 2\]"),
        (s, np.zeros((3, 3)), r"goals must have shape"),
    ]
    for starts, goals, msg in cases:
        with pytest.raises(ValueError, match=msg):
            ENV.reset_to(starts, goals, p)
    # the same scene in a larger team is out of shape too
    with pytest.raises(ValueError, match="num_robots=6"):
        ENV.reset_to(s, g, EnvParams(num_robots=6))
    # one_sided with more robots than its column holds leaves the arena: refused, not clipped
    s12, g12 = scenarios.one_sided(None, 12)
    with pytest.raises(ValueError, match="outside the arena"):
        ENV.reset_to(s12, g12, EnvParams(num_robots=12))


# ------------------------------------------------------------------ the benchmark's baseline
def test_benchmark_numpy_world_matches_jax():
    """The NumPy loop of experiments/bench_env.py is this world (so its ratio means something)."""
    from experiments.bench_env import NumpyWorld

    p = EnvParams(num_robots=4, num_neighbors=2)
    world = NumpyWorld(p, seed=0)
    assert min_pair_distance(world.pos) >= p.safe_distance
    np.testing.assert_allclose(world.obs(), ref_obs(world.pos, world.vel, world.goal, p)[0])
    pos, goal = _scene_reward_cases()
    st = make_state(pos, goal, vel=np.full((4, 2), 0.3))
    world.pos, world.vel, world.goal, world.t = (
        np.asarray(st.pos, np.float64),
        np.asarray(st.vel, np.float64),
        np.asarray(st.goal, np.float64),
        0,
    )
    rng = np.random.default_rng(0)
    for _ in range(20):
        a = rng.uniform(-2, 2, (4, 2))
        obs, st, r, *_ = J_STEP_ENV(KEY, st, jnp.asarray(a, jnp.float32), p)
        o_np, r_np, term, trunc, _ = world.step_env(a)
        np.testing.assert_allclose(world.pos, st.pos, atol=1e-4)
        np.testing.assert_allclose(o_np, obs, atol=1e-4)
        np.testing.assert_allclose(r_np, r, atol=1e-4)
        world.pos, world.vel = np.asarray(st.pos, np.float64), np.asarray(st.vel, np.float64)
    world.t = p.episode_length - 1
    _, _, _, trunc, info = world.step(np.zeros((4, 2)))
    assert trunc and world.t == 0 and "final_obs" in info
