"""The decentralized safety filter (``masac_jax.safety``): unchanged actions without neighbours,
locality, bounds, safety on a head-on scene, padded worlds and option validation."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import EnvParams, MultiRobotEnv, obs_dim, obs_layout
from masac_jax.baselines.rvo2 import linear_program2, linear_program3
from masac_jax.evaluate import rollout
from masac_jax.safety import SafetyFilter, SafetyOptions, filter_actions

LAYOUTS = {
    "relative": {},
    "gap": {"observe_neighbor_gap": True},
    "paper": {"obs_mode": "paper", "index_slots": 3},
}


def goal_seeker(params: EnvParams, speed: float = 0.5):
    """Straight to the goal at ``speed`` (the world's law inverted), no avoidance."""
    lay = obs_layout(params)

    def act(obs):
        g = obs[..., lay["goal_rel"]]
        v = speed * g / jnp.maximum(jnp.linalg.norm(g, axis=-1, keepdims=True), 1e-6)
        vel = obs[..., lay["vel"]]
        a = (v - (1.0 - params.damping) * vel) / (params.dt * params.max_accel)
        return jnp.clip(a, -1.0, 1.0)

    return act


def _obs(params: EnvParams, pos, vel, goal):
    env = MultiRobotEnv()
    _, state = env.init_state(jnp.asarray(pos), jnp.asarray(goal), params)
    state = state.replace(vel=jnp.asarray(vel, jnp.float32))
    return env.get_obs(state, params)


# three robots converging on the origin, close enough for every filter to act
CLOSE_POS = [[-0.25, 0.0], [0.25, 0.02], [0.0, 0.3]]
CLOSE_VEL = [[0.5, 0.0], [-0.5, 0.0], [0.0, -0.4]]
CLOSE_GOAL = [[1.0, 0.0], [-1.0, 0.0], [0.0, -1.0]]


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
@pytest.mark.parametrize("method", ["orca", "cbf"])
def test_action_unchanged_but_clipped_without_visible_neighbours(layout, method):
    params = EnvParams(num_robots=3, sensing_radius=0.5, **LAYOUTS[layout])
    obs = _obs(
        params, [[-0.8, 0.0], [0.8, 0.0], [0.0, 0.8]], [[0.3, 0.0], [-0.3, 0.0], [0, 0]], CLOSE_GOAL
    )
    assert float(obs[:, obs_layout(params)["neighbors"]].sum()) == 0.0  # nobody visible
    actions = jnp.array([[0.3, -0.2], [2.5, -7.0], [-1.0, 1.0]])
    out = jax.jit(lambda o, a: filter_actions(o, a, params, SafetyOptions(method=method)))(
        obs, actions
    )
    np.testing.assert_array_equal(np.asarray(out), np.clip(np.asarray(actions), -1, 1))


def test_action_unchanged_with_no_neighbour_slots():
    params = EnvParams(num_robots=2, num_neighbors=0)
    obs = _obs(params, [[-0.1, 0.0], [0.1, 0.0]], [[0.5, 0], [-0.5, 0]], [[1, 0], [-1, 0]])
    actions = jnp.array([[1.0, 0.0], [-3.0, 0.5]])
    out = jax.jit(lambda o, a: filter_actions(o, a, params, SafetyOptions()))(obs, actions)
    np.testing.assert_array_equal(np.asarray(out), [[1.0, 0.0], [-1.0, 0.5]])


@pytest.mark.parametrize("method", ["orca", "cbf"])
def test_robot_action_depends_only_on_its_own_observation_row(method):
    params = EnvParams(num_robots=3)
    obs = _obs(params, CLOSE_POS, CLOSE_VEL, CLOSE_GOAL)
    actions = goal_seeker(params)(obs)
    fn = jax.jit(lambda o, a: filter_actions(o, a, params, SafetyOptions(method=method)))
    base = np.asarray(fn(obs, actions))
    assert np.abs(base - np.asarray(actions)).max() > 1e-2  # the filter acts on this scene
    key = jax.random.PRNGKey(1)
    for i in range(3):
        key, k1, k2 = jax.random.split(key, 3)
        others = jnp.arange(3) != i
        noise_obs = jax.random.normal(k1, obs.shape)
        noise_act = jax.random.uniform(k2, actions.shape, minval=-1, maxval=1)
        obs2 = jnp.where(others[:, None], obs + noise_obs, obs)
        act2 = jnp.where(others[:, None], noise_act, actions)
        out = np.asarray(fn(obs2, act2))
        np.testing.assert_array_equal(out[i], base[i])


@pytest.mark.parametrize("method", ["orca", "cbf"])
def test_output_finite_and_in_unit_box_also_for_nonfinite_actions(method):
    params = EnvParams(num_robots=3, observe_neighbor_gap=True)
    lay, k = obs_layout(params), params.num_neighbors
    n = 512
    keys = jax.random.split(jax.random.PRNGKey(7), 5)
    obs = jax.random.normal(keys[0], (n, 1, obs_dim(params))) * 0.5
    slots = obs[..., lay["neighbors"]].reshape(n, 1, k, -1)
    mask = jax.random.bernoulli(keys[1], 0.6, (n, 1, k, 1)).astype(jnp.float32)
    slots = jnp.concatenate([slots[..., :-1] * mask, mask], axis=-1)
    obs = obs.at[..., lay["neighbors"]].set(slots.reshape(n, 1, -1))
    actions = jax.random.uniform(keys[2], (n, 1, 2), minval=-3, maxval=3)
    bad = jnp.array([jnp.nan, jnp.inf, -jnp.inf, 0.5])
    pick = jax.random.randint(keys[3], (n, 1, 2), 0, 4)
    replace = jax.random.bernoulli(keys[4], 0.3, (n, 1, 2))
    actions = jnp.where(replace, bad[pick], actions)
    out = jax.jit(lambda o, a: filter_actions(o, a, params, SafetyOptions(method=method)))(
        obs, actions
    )
    out = np.asarray(out)
    assert np.isfinite(out).all()
    assert (np.abs(out) <= 1.0).all()
    # a robot with no visible neighbour and a non-finite action stays still, as in the world
    quiet = (np.asarray(mask).sum(axis=(1, 2, 3)) == 0) & ~np.isfinite(np.asarray(actions)).all(
        axis=(1, 2)
    )
    assert quiet.any()
    np.testing.assert_array_equal(out[quiet], 0.0)


@pytest.mark.parametrize("layout", sorted(LAYOUTS))
def test_filter_keeps_head_on_pair_apart_where_goal_seeker_collides(layout):
    params = EnvParams(num_robots=2, episode_length=60, **LAYOUTS[layout])
    starts = jnp.array([[-0.8, 0.0], [0.8, 0.0]])
    goals = starts[::-1]
    act = goal_seeker(params)
    controllers = {"raw": lambda key, obs, state: act(obs)}
    for method in ("orca", "cbf"):
        controllers[method] = SafetyFilter(act, params, SafetyOptions(method=method)).controller

    @jax.jit
    def measure():
        out = {}
        for name, ctrl in controllers.items():
            r = rollout(ctrl, starts, goals, params, jax.random.PRNGKey(0))
            out[name] = (r.min_distance.min(), r.collision_pairs.sum())
        return out

    res = {k: (float(d), int(c)) for k, (d, c) in measure().items()}
    assert res["raw"][1] > 0 and res["raw"][0] < 0.1  # the goal seeker drives through
    for method in ("orca", "cbf"):
        dist, pairs = res[method]
        assert pairs == 0, res
        assert dist > params.safe_distance + 0.01, res
        assert dist > res["raw"][0] + 0.2, res


def test_padded_world_gives_active_robots_the_same_filtered_actions():
    small = EnvParams(num_robots=3, episode_length=30)
    padded = small.replace(num_robots=5)
    starts = jnp.array(CLOSE_POS + [[-0.2, 0.0], [0.3, 0.3]])  # parked slots over the team
    goals = jnp.array(CLOSE_GOAL + [[0.0, 0.0], [0.0, 0.0]])
    active = jnp.arange(5) < 3

    def run(params, s, g, act_mask):
        ctrl = SafetyFilter(goal_seeker(params), params).controller
        return rollout(ctrl, s, g, params, jax.random.PRNGKey(0), active=act_mask).action

    a3 = jax.jit(lambda: run(small, starts[:3], goals[:3], None))()
    a5 = jax.jit(lambda: run(padded, starts, goals, active))()
    np.testing.assert_allclose(np.asarray(a5[:, :3]), np.asarray(a3), atol=1e-5)
    raw = jax.jit(
        lambda: (
            rollout(
                lambda k, o, s: goal_seeker(small)(o),
                starts[:3],
                goals[:3],
                small,
                jax.random.PRNGKey(0),
            ).action
        )
    )()
    assert np.abs(np.asarray(a3) - np.asarray(raw)).max() > 1e-2  # the filter acted


def test_linear_program3_keeps_hard_lines():
    # the box |v| <= 0.2 per axis (hard) and two contradictory half-planes v_x >= 0.5, v_x <= -0.5
    dirs = jnp.array([[0, 1], [0, -1], [-1, 0], [1, 0], [0, -1], [0, 1]], jnp.float32)
    points = jnp.array([[0.2, 0], [-0.2, 0], [0, 0.2], [0, -0.2], [0.5, 0], [-0.5, 0]], jnp.float32)
    mask = jnp.ones(6, bool)

    @jax.jit
    def solve():
        failed, line, v = linear_program2(dirs, points, mask, 1.0, jnp.array([0.0, 0.1]))
        return failed, linear_program3(dirs, points, mask, line, 1.0, v, num_hard=4)

    failed, v = solve()
    assert bool(failed)
    assert (np.abs(np.asarray(v)) <= 0.2 + 1e-5).all(), v


@pytest.mark.parametrize(
    ("kwargs", "field"),
    [
        ({"method": "qp"}, "method"),
        ({"margin": -0.01}, "margin"),
        ({"margin": float("nan")}, "margin"),
        ({"margin": "0.1"}, "margin"),
        ({"time_horizon": 0.0}, "time_horizon"),
        ({"time_horizon": float("inf")}, "time_horizon"),
        ({"cbf_rate": 0.0}, "cbf_rate"),
        ({"cbf_rate": 1.5}, "cbf_rate"),
    ],
)
def test_bad_option_raises_value_error_naming_field(kwargs, field):
    with pytest.raises(ValueError, match=f"SafetyOptions.{field}"):
        SafetyOptions(**kwargs)


def test_bad_world_or_shapes_raise_value_error_naming_field():
    act = goal_seeker(EnvParams())
    with pytest.raises(ValueError, match="observe_neighbor_velocity"):
        SafetyFilter(act, EnvParams(observe_neighbor_velocity=False))
    safe = SafetyFilter(act, EnvParams())
    with pytest.raises(ValueError, match="EnvParams.observe_neighbor_gap"):
        safe.check_params(EnvParams(observe_neighbor_gap=True))
    with pytest.raises(ValueError, match="actions must have shape"):
        filter_actions(
            jnp.zeros((3, obs_dim(EnvParams()))), jnp.zeros((2, 2)), EnvParams(), SafetyOptions()
        )
