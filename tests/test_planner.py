"""HybridPlanner: team sizes, batching, compile count, decentralization, the back-end alone
(``smooth``), saved results, front-ends, and bad input."""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from policies import FIELDS, random_policy

import qp
from envs import EnvParams, scenarios
from masac_jax.baselines.orca import WORLD_TUNED, ORCAController
from masac_jax.evaluate import episode_metrics, rollout
from masac_jax.planner import HybridPlanner, PlanResult, hold_at_goal, retry_batch


@pytest.fixture(scope="module")
def policy():
    return random_policy()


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


@pytest.fixture(scope="module")
def batch(policy):
    """The paper's back-end (min_snap_corridor) on 4 random scenes, and its planner."""
    planner = HybridPlanner(policy)
    keys = jax.random.split(jax.random.PRNGKey(3), 4)
    starts, goals = jax.vmap(lambda k: scenarios.random(k))(keys)
    return planner, starts, goals, planner.plan(starts, goals)


def test_batch_equals_unbatched_and_no_recompile(batch):
    planner, starts, goals, res = batch
    assert res.waypoints.shape == (4, 3, 51, 2)
    assert planner.traces == 2  # the front-end's program and the back-end's
    one = planner.plan(starts[2], goals[2])
    assert np.allclose(one.waypoints, res.waypoints[2], atol=1e-5)
    assert np.allclose(one.trajectory.coeffs, res.trajectory.coeffs[2], atol=1e-4)
    traces = planner.traces
    planner.plan(starts + 0.01, goals - 0.01)  # same shapes, new values
    assert planner.traces == traces
    again = planner.smooth(res.waypoints, goals)  # the plan's compiled back-end, shared
    assert planner.traces == traces + 1
    np.testing.assert_array_equal(again.trajectory.coeffs, res.trajectory.coeffs)


def test_plan_reports_the_back_ends_own_result(batch):
    """The trajectories and solver status are qp.smooth's on the planner's waypoints, in the
    planner's world, ending at the front-end's final velocity."""
    planner, _, _, res = batch
    wp = res.waypoints
    end_vel = (wp[..., -1, :] - wp[..., -2, :]) / 0.1  # the front-end's final velocity
    direct = qp.smooth(wp, 0.1, world=planner.env_params(3), end_vel=end_vel)
    np.testing.assert_allclose(res.trajectory.coeffs, direct.coeffs, atol=1e-5)
    for name in ("converged", "fallback", "infeasible"):
        np.testing.assert_array_equal(getattr(res.status, name), getattr(direct.status, name))
    assert res.status.converged.shape == (4, 3) and bool(res.status.converged.any())
    assert np.all(np.isfinite(res.trajectory.coeffs))


def test_arrival_matches_the_front_end_metrics(batch):
    """arrival_step is each robot's term of Table III's total time, and reached all is success."""
    _, _, goals, res = batch
    assert res.arrival_step.dtype == jnp.int32
    np.testing.assert_array_equal(res.arrival_step.sum(-1), res.frontend["total_time"])
    np.testing.assert_array_equal(res.reached.all(-1), res.frontend["success"] > 0)
    for b, n in zip(*np.nonzero(np.asarray(res.reached)), strict=True):
        k = int(res.arrival_step[b, n])
        d = np.linalg.norm(np.asarray(res.waypoints[b, n, k] - goals[b, n]))
        assert d < 0.1  # within goal_radius at the arrival step
        before = np.linalg.norm(np.asarray(res.waypoints[b, n, 1:k] - goals[b, n]), axis=-1)
        assert np.all(before >= 0.1)  # and not before


def test_smooth_equals_the_back_end_half_of_plan(batch):
    planner, _, goals, res = batch
    alone = planner.smooth(res.waypoints, goals)
    np.testing.assert_array_equal(alone.trajectory.coeffs, res.trajectory.coeffs)
    for k in res.backend:
        np.testing.assert_array_equal(alone.backend[k], res.backend[k])
    np.testing.assert_array_equal(alone.arrival_step, res.arrival_step)
    np.testing.assert_array_equal(alone.reached, res.reached)
    np.testing.assert_array_equal(alone.min_distance_smooth, res.min_distance_smooth)
    assert alone.frontend == {}
    one = planner.smooth(res.waypoints[1])  # one scene; goals default to the last waypoints
    assert one.waypoints.shape == (3, 51, 2) and bool(one.reached.all())


def test_front_end_is_the_front_end_half_of_plan(batch):
    """``front_end`` runs plan's own compiled front-end program, without the back-end."""
    planner, starts, goals, res = batch
    traces = planner.traces
    front = planner.front_end(starts, goals)
    assert planner.traces == traces
    np.testing.assert_array_equal(front["waypoints"], res.waypoints)
    np.testing.assert_array_equal(front["arrival_step"], res.arrival_step)
    for k in res.frontend:
        np.testing.assert_array_equal(front["frontend"][k], res.frontend[k])
    one = planner.front_end(starts[1], goals[1])
    assert one["waypoints"].shape == (3, 51, 2)
    assert float(one["frontend"]["success"]) == float(res.frontend["success"][1])


def test_save_and_load_round_trip_exactly(batch, tmp_path):
    _, _, _, res = batch
    path = res.save(tmp_path / "plan.json", metadata={"scene": "random"})
    back = PlanResult.load(path)
    same = jax.tree.map(
        lambda a, b: np.asarray(a).dtype == np.asarray(b).dtype and np.array_equal(a, b),
        res.to_numpy(),
        back,
    )
    assert all(jax.tree.leaves(same))
    assert (back.dt, back.arena_half_size, back.trajectory.method) == (
        0.1,
        1.0,
        res.trajectory.method,
    )
    np.testing.assert_array_equal(
        back.sample(jnp.linspace(0, 5, 7)), res.sample(jnp.linspace(0, 5, 7))
    )
    (tmp_path / "other.json").write_text('{"starts": []}')
    with pytest.raises(ValueError, match=r"other\.json is not a saved PlanResult"):
        PlanResult.load(tmp_path / "other.json")
    (tmp_path / "cut.json").write_text(path.read_text()[:100])
    with pytest.raises(ValueError, match=r"cut\.json is not a saved PlanResult: invalid JSON"):
        PlanResult.load(tmp_path / "cut.json")


def _top_speed_turn(accel: float, mirror: bool = False) -> np.ndarray:
    """One robot's waypoints ``[25, 2]`` driven by the world itself: 12 steps of the action
    ``accel * (1, 1)``, then 12 of ``accel * (1, -1)`` (x mirrored with ``mirror``). At
    ``accel = 1`` the robot turns at the world's top speed of 0.4 m/s per axis, where the
    continuous action bound leaves no room to turn inside the boxes on the front-end's timing."""
    sx = -1.0 if mirror else 1.0
    v, x, pts = np.zeros(2), np.array([-0.8 * sx, -0.3]), []
    pts.append(x.copy())
    for k in range(24):
        v = 0.75 * v + 0.1 * accel * np.array([sx, 1.0 if k < 12 else -1.0])
        x = x + 0.1 * v
        pts.append(x.copy())
    return np.asarray(pts)


def test_retry_batch_pads_to_powers_of_two_and_three_quarters_of_them():
    got = [retry_batch(n) for n in range(1, 14)]
    assert got == [1, 2, 3, 4, 6, 6, 8, 8, 12, 12, 12, 12, 16]
    assert retry_batch(66) == 96 and retry_batch(97) == 128
    assert all(n <= retry_batch(n) < 1.5 * n + 1 for n in range(1, 600))
    with pytest.raises(ValueError, match="retry_batch needs n >= 1"):
        retry_batch(0)


def test_infeasible_scene_is_stretched_until_drivable(policy, tmp_path):
    """Scenes with no drivable plan on the front-end's timing are planned again, stretched by
    the first factor of ``retime`` that makes the whole team feasible (five such scenes: a
    sub-batch padded to six; the last two repeat two others and get their plans); a scene no
    factor helps keeps its unstretched result, flagged; the feasible scene is left exactly as it
    was; ``retime=()`` keeps the timing and flags."""
    still = np.broadcast_to([0.6, 0.7], (25, 2))  # a teammate at rest, far away
    jump = _top_speed_turn(0.5)
    jump[16:, 1] += 0.6  # 0.6 m in one step: no factor makes this drivable
    turns = [_top_speed_turn(1.0), _top_speed_turn(1.0, True)]
    robot0 = [_top_speed_turn(0.5), *turns, jump, *turns]
    wp = np.stack([np.stack([r, still]) for r in robot0])  # [6 scenes, 2 robots, 25, 2]
    fixed = HybridPlanner(policy, retime=()).smooth(wp)
    assert np.asarray(fixed.status.feasible).all(-1).tolist() == [True] + [False] * 5
    assert np.asarray(fixed.time_scale).tolist() == [1.0] * 6
    planner = HybridPlanner(policy, retime=(1.1, 1.5))  # two of RETIME's factors: fewer compiles
    res = planner.smooth(wp)
    assert np.asarray(res.time_scale).tolist() == pytest.approx([1.0, 1.1, 1.1, 1.0, 1.1, 1.1])
    assert np.asarray(res.status.feasible).all(-1).tolist() == [True, True, True, False, True, True]
    np.testing.assert_allclose(res.duration, [2.4, 2.64, 2.64, 2.4, 2.64, 2.64], rtol=1e-6)
    retried = {k[1] for k in planner._compiled if k[0] == "backend" and k[3] == 1.1}
    assert retried == {6}  # the five retried scenes ran padded to six
    for b, same in ((4, 1), (5, 2)):  # a repeated scene gets the plan of its first copy
        np.testing.assert_array_equal(res.trajectory.coeffs[b], res.trajectory.coeffs[same])
    for b in (0, 3):  # untouched: the feasible scene, and the one no factor helps
        np.testing.assert_array_equal(res.trajectory.coeffs[b], fixed.trajectory.coeffs[b])
        np.testing.assert_array_equal(res.status.iterations[b], fixed.status.iterations[b])
    params = planner.env_params(2)
    act, _ = qp.action_profile(res.trajectory, params)
    before, _ = qp.action_profile(fixed.trajectory, params)
    assert float(act[1:3].max()) <= 1.0 + 1e-3 < float(before[1:3, 0].min())
    for b in (1, 2):
        scene = jax.tree.map(lambda x, b=b: x[b], res.trajectory)
        steps = qp.step_actions(scene, params)  # the world's actions over the 2.64 s
        assert steps.shape[-2] == 26 and float(jnp.abs(steps).max()) <= 1.0 + 1e-3
    # the stretched plan keeps its boxes: within 0.1 m per axis of the polyline on the stretched
    # clock at every 0.05 s sample
    t = np.arange(53) * 0.05
    centre = np.stack([np.interp(t, np.arange(25) * 0.11, wp[1, 0, :, a]) for a in (0, 1)], -1)
    assert float(np.abs(np.asarray(res.sample(t))[1, 0] - centre).max()) <= 0.1 + 1e-3
    back = PlanResult.load(res.save(tmp_path / "stretched.json"))
    np.testing.assert_array_equal(back.time_scale, res.time_scale)
    np.testing.assert_allclose(back.duration, res.duration)
    with pytest.raises(ValueError, match=r"retime must be increasing finite factors > 1"):
        HybridPlanner(policy, retime=(1.2, 1.1))
    with pytest.raises(ValueError, match=r"retime must be increasing finite factors > 1"):
        HybridPlanner(policy, retime=(0.9,))
    with pytest.raises(TypeError, match=r"retime must be a sequence of floats"):
        HybridPlanner(policy, retime=1.1)


def test_decentralized_execution(policy):
    """Robot 0's first move depends only on what robot 0 senses."""
    obs = dict(FIELDS, sensing_radius=0.6, num_neighbors=1)
    pol = random_policy(obs, seed=1)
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


def test_orca_frontend_waypoints_are_its_rollout():
    """With ORCA as the front-end, the waypoints are ORCA's own world rollout up to each robot's
    arrival (WORLD_TUNED resolves the crossing scene within 100 steps, without collisions)."""
    params = EnvParams(episode_length=100)
    ctrl = ORCAController(params, **WORLD_TUNED)
    planner = HybridPlanner(ctrl, backend="cubic_spline", env={"episode_length": 100})
    starts, goals = scenarios.crossing()
    res = planner.plan(starts, goals)
    r = rollout(ctrl.controller, starts, goals, params, jax.random.PRNGKey(0))
    assert bool(res.reached.all())
    for i, k in enumerate(np.asarray(res.arrival_step)):
        np.testing.assert_allclose(res.waypoints[i, : k + 1], r.pos[: k + 1, i], atol=1e-6)
    want = episode_metrics(r)
    for name in ("success", "total_time", "total_distance", "collisions"):
        np.testing.assert_allclose(res.frontend[name], want[name], rtol=1e-6)
    assert float(res.frontend["collisions"]) == 0
    assert float(res.min_distance_waypoints) >= params.safe_distance


def test_frontends_by_name():
    planner = HybridPlanner("scripted", backend="polyline")
    res = planner.plan(*scenarios.crossing())
    assert bool(res.reached.all())
    with pytest.raises(ValueError, match=r"unknown front-end 'bezier'"):
        HybridPlanner("bezier")
    with pytest.raises(TypeError, match="frontend must be a Policy"):
        HybridPlanner(3.0, backend="polyline").plan(*scenarios.crossing())


def test_unknown_backend_option_raises_qp_smooths_error(policy):
    with pytest.raises(ValueError) as ours:
        HybridPlanner(policy, backend_options={"half_lenght": 0.05})
    with pytest.raises(ValueError) as theirs:
        qp.smooth(np.zeros((5, 2), np.float32), 0.1, half_lenght=0.05)
    assert str(ours.value) == str(theirs.value)
    assert "'half_lenght'" in str(ours.value)
    with pytest.raises(ValueError, match="order must be"):
        HybridPlanner(policy, backend_options={"order": 9})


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


@pytest.mark.parametrize(
    ("waypoints", "goals", "match"),
    [
        (np.zeros((3, 51)), None, r"waypoints must be \[n, n, 2\]"),
        (np.full((3, 51, 2), np.nan), None, "waypoints must be finite"),
        (np.zeros((3, 1, 2)), None, "at least two waypoints"),
        (np.zeros((3, 51, 2)), np.zeros((4, 2)), r"goals must be \[3, 2\]"),
    ],
)
def test_smooth_bad_input(policy, waypoints, goals, match):
    with pytest.raises(ValueError, match=match):
        HybridPlanner(policy, backend="polyline").smooth(waypoints, goals)


def test_plots_of_one_scene_of_a_batch(batch, tmp_path):
    from masac_jax import plotting

    _, _, goals, res = batch
    fig = plotting.plot_plan(res, tmp_path / "plan.png", scene=2, boxes=(0.1, 0.1))
    dashed = [line for line in fig.axes[0].lines if line.get_linestyle() == "--"]
    np.testing.assert_allclose(dashed[1].get_xydata(), res.waypoints[2, 1], atol=1e-6)
    assert (tmp_path / "plan.png").read_bytes()[:4] == b"\x89PNG"
    fig = plotting.plot_profile(res, robot=1, scene=2)
    assert len(fig.axes) == 4
    gif = plotting.animate_plan(res, tmp_path / "a.gif", scene=2, frames=5)
    assert gif.read_bytes()[:3] == b"GIF"
    with pytest.raises(ValueError, match=r"scene must be in \[0, 4\), got 4"):
        plotting.plot_plan(res, scene=4)
    with pytest.raises(ValueError, match=r"robot must be in \[0, 3\), got 3"):
        plotting.plot_profile(res, robot=3)


def test_backends_figure_marks_the_continuous_closest_approach(batch, tmp_path):
    from masac_jax import plotting

    _, _, _, res = batch
    one = jax.tree.map(lambda x: x[1], res.to_numpy())
    dist, t, i, j = plotting.closest_approach(one)
    assert dist == pytest.approx(float(res.min_distance_smooth[1]), abs=1e-3) and i != j
    # a distance of the sampled trajectories at the reported instant, between those robots
    at = np.asarray(one.sample(np.array([t])))[:, 0]
    assert np.linalg.norm(at[i] - at[j]) == pytest.approx(dist, abs=1e-6)
    fig = plotting.plot_backends({"a": res, "b": res}, tmp_path / "b.png", scene=1)
    assert len(fig.axes) == 2 and f"closest approach {dist:.3f} m" in fig.axes[1].get_title()
    assert (tmp_path / "b.png").read_bytes()[:4] == b"\x89PNG"


def test_breakdown_times_each_program_of_one_call_and_counts_its_iterations(batch):
    """``bench_plan --breakdown``: the front-end, the back-end and one retry per stretch factor
    still needed, on the call's own scenes, and the iteration statistics of the back-end's first
    pass (the planner's compiled programs, so nothing compiles again)."""
    from experiments.bench_plan import breakdown

    planner, starts, goals, res = batch
    traces = planner.traces
    bd = breakdown(planner, np.asarray(starts), np.asarray(goals), reps=1)
    assert planner.traces == traces
    names = [st["stage"] for st in bd["stages"]]
    assert names[:2] == ["front-end rollouts", "back-end on the front-end's timing"]
    assert all(st["ms_per_scene"] > 0 for st in bd["stages"]) and bd["plan_ms_per_scene"] > 0
    first = planner._program("backend", 4, 3)(res.waypoints)
    infeasible = int((~np.asarray(first["status"].feasible).all(-1)).sum())
    retries = bd["stages"][2:]
    assert (retries[0]["scenes"] if retries else 0) == infeasible
    assert [st["batch"] for st in retries] == [retry_batch(st["scenes"]) for st in retries]
    iters = np.asarray(first["status"].iterations)
    assert bd["iterations"]["mean"] == pytest.approx(float(iters.mean()))
    assert bd["iterations"]["max"] == int(iters.max()) == bd["iterations"]["group_slowest_mean"]
