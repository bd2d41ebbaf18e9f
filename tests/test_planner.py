"""HybridPlanner: team sizes, batching, compile count, decentralization and bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import EnvParams, scenarios
from masac_jax.networks import Actor
from masac_jax.orca import ORCAController
from masac_jax.planner import HybridPlanner, hold_at_goal
from masac_jax.policy import Policy

OBS = {
    "num_neighbors": 2,
    "index_slots": 3,
    "observe_neighbor_velocity": True,
    "sensing_radius": float("inf"),
    "safe_distance": 0.3,
}


def _random_policy(obs_params=OBS, seed=0) -> Policy:
    dim = EnvParams(num_robots=1, **obs_params)
    from envs import obs_dim

    actor = Actor((32, 32))
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    params = jax.vmap(actor.init, (0, None))(keys, jnp.zeros(obs_dim(dim)))
    return Policy(params, (32, 32), obs_params)


@pytest.fixture(scope="module")
def policy():
    return _random_policy()


@pytest.mark.parametrize("scene", ["crossing", "one_sided", "bilateral"])
def test_plan_shapes_for_3_6_12_robots(policy, scene):
    n, h = scenarios.scenario_arena(scene)
    planner = HybridPlanner(policy, backend="min_snap", env={"arena_half_size": h})
    s, g = scenarios.get(scene)()
    r = planner.plan(s, g)
    t = planner.env_params(n).episode_length
    assert r.waypoints.shape == (n, t + 1, 2)
    assert r.sample(jnp.linspace(0.0, 5.0, 11)).shape == (n, 11, 2)
    assert r.backend["cost_energy"].shape == (n,)
    assert r.status.converged.shape == (n,)
    assert r.frontend["success"].shape == ()
    assert np.isfinite(float(r.min_distance_smooth))
    # min_snap pins the waypoints: the trajectory passes through them at the step times.
    at_steps = r.sample(jnp.arange(t + 1) * 0.1)
    assert np.allclose(at_steps, r.waypoints, atol=1e-4)


def test_batch_equals_unbatched_and_no_recompile(policy):
    planner = HybridPlanner(policy)  # the paper's back-end: min_snap_corridor
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    starts, goals = jax.vmap(lambda k: scenarios.random(k))(keys)
    batch = planner.plan(starts, goals)
    assert batch.waypoints.shape == (4, 3, 51, 2)
    assert planner.traces == 1
    one = planner.plan(starts[2], goals[2])
    assert np.allclose(one.waypoints, batch.waypoints[2], atol=1e-5)
    assert np.allclose(one.trajectory.coeffs, batch.trajectory.coeffs[2], atol=1e-4)
    traces = planner.traces
    planner.plan(starts + 0.01, goals - 0.01)  # same shapes, new values
    assert planner.traces == traces
    assert bool(np.all(batch.status.converged | batch.status.fallback))
    assert np.all(np.isfinite(batch.trajectory.coeffs))


def test_decentralized_execution(policy):
    """Robot 0's first move depends only on what robot 0 senses."""
    obs = dict(OBS, sensing_radius=0.6, num_neighbors=1)
    pol = _random_policy(obs, seed=1)
    planner = HybridPlanner(pol, backend="polyline")
    starts = np.array([[-0.8, -0.8], [-0.3, -0.8], [0.7, 0.7]], np.float32)
    goals = np.array([[0.8, 0.8], [0.8, -0.8], [-0.8, 0.7]], np.float32)
    moved = starts.copy()
    moved[2] = [0.6, 0.3]  # robot 2 stays far outside robot 0's sensing radius
    a = planner.plan(starts, goals).waypoints[0, 1]
    b = planner.plan(moved, goals).waypoints[0, 1]
    assert np.allclose(a, b, atol=1e-7)
    near = starts.copy()
    near[2] = [-0.8, -0.35]  # now robot 2 is robot 0's nearest neighbour
    c = planner.plan(near, goals).waypoints[0, 1]
    assert not np.allclose(a, c, atol=1e-7)


def test_hold_at_goal():
    pos = jnp.array([[[0.0, 0.0]], [[0.5, 0.0]], [[0.95, 0.0]], [[1.05, 0.0]]])  # [T+1, N, 2]
    reached = jnp.array([[False], [True], [False]])
    wp = hold_at_goal(pos, reached, jnp.array([[1.0, 0.0]]), settle_steps=2)
    assert wp.shape == (1, 4, 2)
    # reached after step 2 (waypoint 2, x = 0.95), then glides onto the goal over 2 steps
    assert np.allclose(wp[0, :, 0], [0.0, 0.5, 0.95, 0.975])


def test_orca_frontend_runs():
    params = EnvParams()
    planner = HybridPlanner(ORCAController(params), backend="cubic_spline")
    r = planner.plan(*scenarios.crossing())
    assert r.waypoints.shape == (3, 51, 2)
    assert np.all(np.isfinite(r.trajectory.coeffs))


@pytest.mark.parametrize(
    ("starts", "goals", "match"),
    [
        (np.zeros((3, 3)), np.zeros((3, 3)), r"starts must be \[n_robots, 2\]"),
        (np.zeros((3, 2)), np.zeros((4, 2)), "same shape"),
        (
            [[0.0, 0.0], [0.5, 0.0], [np.nan, 0.5]],
            [[0.5, 0.5], [-0.5, 0.5], [0.0, -0.5]],
            r"starts\[2\] is not finite",
        ),
        (
            [[0.0, 0.0], [0.5, 0.0], [1.5, 0.5]],
            [[0.5, 0.5], [-0.5, 0.5], [0.0, -0.5]],
            r"starts\[2\] .* outside the arena",
        ),
        (
            [[0.0, 0.0], [0.1, 0.0], [0.5, 0.5]],
            [[0.5, 0.5], [-0.5, 0.5], [0.0, -0.5]],
            r"starts\[0\] and starts\[1\] .* closer than safe_distance",
        ),
    ],
)
def test_bad_input(policy, starts, goals, match):
    planner = HybridPlanner(policy, backend="polyline")
    with pytest.raises(ValueError, match=match):
        planner.plan(starts, goals)


def test_bad_batch_names_scene_and_team_size(policy):
    planner = HybridPlanner(policy, backend="polyline", team_sizes=(3,))
    s, g = scenarios.crossing()
    bad = np.stack([np.asarray(s), np.asarray(s)])
    bad[1, 1] = bad[1, 0]
    with pytest.raises(ValueError, match=r"scene 1: starts\[0\] and starts\[1\]"):
        planner.plan(bad, np.stack([g, g]))
    with pytest.raises(ValueError, match=r"serves teams of \(3,\) robots, got 6"):
        planner.plan(*scenarios.one_sided())
    with pytest.raises(ValueError, match="backend must be one of"):
        HybridPlanner(policy, backend="bezier")
