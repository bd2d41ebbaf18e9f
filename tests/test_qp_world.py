"""Back-end with the world's rows: drivable plans, separation between robots, status, bad input.

The team: three robots in the default world over 3 s (31 waypoints). Robot 1 swerves around robot
0 so that their waypoints keep exactly 0.32 m; the paper's corridor QP smooths the swerve away,
the world rows must keep ``safe_distance`` (0.3 m) in continuous time.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from qp_reference import coefficients, osqp_solve, problem, snap_cost_of

import qp
from envs import EnvParams, MultiRobotEnv
from qp import polygon, separation
from qp.corridor import Static
from qp.rows import RowKind

DT = 0.1
STEPS = 30
WORLD = EnvParams()
SLACK = 1e-3  # the solver tolerance: rows hold to 0.1 % of their bound


def swerve_team(gap: float = 0.32) -> np.ndarray:
    """``[3, 31, 2]``: robot 0 along x, robot 1 along y pushed radially to keep ``gap`` from
    robot 0, robot 2 far away; rest to rest (smoothstep timing, at most 0.25 m/s)."""
    tau = np.linspace(0.0, 1.0, STEPS + 1)
    s = 3 * tau**2 - 2 * tau**3
    a = np.stack([-0.25 + 0.5 * s, 0.0 * s], -1)
    b = np.stack([0.2 + 0.0 * s, -0.25 + 0.5 * s], -1)
    r = b - a
    d = np.linalg.norm(r, axis=-1, keepdims=True)
    b = b + r / d * np.maximum(0.0, gap - d)
    c = np.stack([0.7 + 0.0 * s, -0.7 + 0.3 * s], -1)
    return np.stack([a, b, c]).astype(np.float32)


def bang_team() -> np.ndarray:
    """``[3, 31, 2]``: three robots far apart driven by the world itself with saturated
    (bang-bang) actions, as the front-end drives them: full speed for most of the episode."""
    env = MultiRobotEnv()
    t = np.arange(STEPS) * DT
    ax = np.where(t < 1.5, 1.0, np.where(t < 2.4, -1.0, 0.0))
    ay = np.where(t < 0.6, 1.0, np.where(t < 1.2, -1.0, np.where(t < 1.8, 0.5, -0.5)))
    acts = np.stack([np.stack([ax, ay], -1), np.stack([-ay, ax], -1), np.stack([ay, -ax], -1)], 1)
    start = jnp.asarray([[-0.8, -0.8], [0.8, -0.8], [0.0, 0.6]], jnp.float32)
    _, state = env.init_state(start, start, WORLD)

    def step(st, a):
        _, st, *_ = env.step_env(None, st, a, WORLD)
        return st, st.pos

    _, pos = jax.lax.scan(step, state, jnp.asarray(acts, jnp.float32))
    return np.asarray(jnp.swapaxes(jnp.concatenate([start[None], pos]), 0, 1))


@pytest.fixture(scope="module")
def team() -> np.ndarray:
    return swerve_team()


@pytest.fixture(scope="module")
def bang() -> tuple[qp.Trajectory, qp.Trajectory]:
    """The world plan and the paper's plan of ``bang_team``."""
    w = bang_team()
    return qp.smooth(w, DT, world=WORLD), qp.smooth(w, DT, world=WORLD, dynamics=False,
                                                    separation=False)  # fmt: skip


@pytest.fixture(scope="module")
def plan(team) -> qp.Trajectory:
    return qp.smooth(team, DT, world=WORLD)


@pytest.fixture(scope="module")
def paper(team) -> qp.Trajectory:
    return qp.smooth(team, DT, world=WORLD, dynamics=False, separation=False)


def test_world_rows_keep_separation_where_the_paper_qp_loses_it(team, plan, paper):
    safe = WORLD.safe_distance
    assert float(qp.min_pairwise_distance(jnp.asarray(team))) >= 0.32 - 1e-6
    lost = float(qp.min_pairwise_distance(paper))
    assert lost < safe - 0.05
    assert np.asarray(paper.status.safe).tolist() == [False, False, True]  # flagged
    kept = float(qp.min_pairwise_distance(plan, interval=0.001))
    assert kept >= safe
    st = plan.status
    assert bool(jnp.all(st.safe)) and bool(jnp.all(st.converged)) and bool(jnp.all(st.feasible))
    assert np.asarray(st.separation_active).tolist() == [True, True, False]
    # The certified bound is a lower bound of the (finely sampled) continuous distance.
    assert safe <= float(jnp.min(st.min_separation)) <= kept + 1e-6
    scene = st.per_scene()
    assert bool(scene.safe) and bool(scene.converged) and not bool(scene.fallback)


def test_plan_is_drivable_in_continuous_time(bang):
    """Waypoints of a saturated front-end: the paper's QP needs more than the action bound, the
    world rows keep ``|acc + (damping/dt) vel| <= max_accel`` at every 0.01 s sample (to the
    tolerance), the speed cap and the arena."""
    plan, paper = bang
    assert bool(jnp.all(plan.status.feasible)), plan.status.reason
    act, speed = qp.action_profile(plan, WORLD, interval=0.01)
    assert float(jnp.max(act)) <= 1.0 + SLACK
    assert float(jnp.min(act)) > 0.95  # saturated: the action rows bind
    assert float(jnp.max(speed)) <= WORLD.max_speed
    t = np.arange(0, 10 * STEPS + 1) * 0.01
    assert float(jnp.max(jnp.abs(plan.evaluate(t)))) <= WORLD.arena_half_size + 1e-6
    assert float(jnp.max(qp.action_profile(paper, WORLD, interval=0.01)[0])) > 1.2


def test_world_driven_by_step_actions_follows_the_plan(bang):
    """Driving ``envs.MultiRobotEnv.step_env`` with the plan's step actions (the exact discrete
    rows keep them in [-1, 1]) reproduces the plan at every step to 2e-4 m (float32, 30 steps),
    while the paper's plan needs actions the world clips and drifts away from it."""
    plan, paper = bang
    actions = qp.step_actions(plan, WORLD)  # [3, 30, 2]
    assert float(jnp.max(jnp.abs(actions))) <= 1.0 + SLACK
    env = MultiRobotEnv()
    start = plan.evaluate(jnp.zeros(1))[:, 0]
    _, state = env.init_state(start, start, WORLD)

    def step(st, a):
        _, st, *_ = env.step_env(None, st, a, WORLD)
        return st, st.pos

    def drive(tr):  # largest distance between the driven world and the plan, m
        _, driven = jax.lax.scan(step, state, jnp.swapaxes(qp.step_actions(tr, WORLD), 0, 1))
        target = jnp.swapaxes(tr.evaluate(jnp.arange(1, STEPS + 1) * DT), 0, 1)  # [30, 3, 2]
        return float(jnp.max(jnp.abs(driven - target)))

    assert drive(plan) <= 2e-4
    assert float(jnp.max(jnp.abs(qp.step_actions(paper, WORLD)))) > 1.2
    assert drive(paper) > 0.01


def test_plan_along_a_wall_stays_inside_the_arena_and_the_world_follows_it():
    """A robot the world drives along the top wall, pushing into it (its waypoints at y = h): the
    plan stays inside the arena at every 1 ms sample between its start and goal on the wall (the
    arena rows are inset by ``qp.corridor.ARENA_INSET``), so the world driven by its step actions
    does not meet the wall, which would stop its velocity, and stays within 2e-4 m of the plan."""
    env, one = MultiRobotEnv(), EnvParams(num_robots=1)
    t = np.arange(STEPS) * DT
    acts = np.stack([np.where(t < 1.5, 0.6, -0.6), np.full_like(t, 0.3)], -1)[:, None]
    start = jnp.asarray([[-0.6, WORLD.arena_half_size]], jnp.float32)
    _, state = env.init_state(start, start, one)

    def step(st, a):
        _, st, *_ = env.step_env(None, st, a, one)
        return st, st.pos

    _, pos = jax.lax.scan(step, state, jnp.asarray(acts, jnp.float32))
    w = np.asarray(jnp.swapaxes(jnp.concatenate([start[None], pos]), 0, 1))  # [1, 31, 2]
    h = WORLD.arena_half_size
    assert np.sum(w[0, :, 1] >= h) >= 10  # the waypoints run along the wall
    plan = qp.smooth(w, DT, world=WORLD)
    assert bool(jnp.all(plan.status.converged)) and bool(jnp.all(plan.status.feasible))
    tf = np.linspace(0.0, STEPS * DT, 3001)
    fine = np.asarray(plan.evaluate(tf))
    assert np.abs(fine).max() <= h + 1e-6  # start and goal are on the wall (float32 rounding)
    inner = fine[:, (tf > 0.1) & (tf < STEPS * DT - 0.1)]
    assert np.abs(inner).max() < h
    _, st0 = env.init_state(start, start, one)
    _, driven = jax.lax.scan(step, st0, jnp.swapaxes(qp.step_actions(plan, WORLD), 0, 1))
    target = jnp.swapaxes(plan.evaluate(jnp.arange(1, STEPS + 1) * DT), 0, 1)
    assert float(jnp.max(jnp.abs(driven - target))) <= 2e-4


def test_waypoints_closer_than_safe_distance_are_planned_and_flagged(plan):
    """Waypoints that pass at 0.2 m: no exception, finite coefficients, the rows ask for what the
    waypoints keep (``relaxed``) and the robots are reported unsafe."""
    close = swerve_team(gap=0.2)
    tr = qp.smooth(close, DT, world=WORLD)
    st = tr.status
    assert bool(jnp.all(jnp.isfinite(tr.coeffs)))
    assert np.asarray(st.relaxed).tolist() == [True, True, False]
    assert np.asarray(st.safe).tolist() == [False, False, True]
    assert float(jnp.min(st.min_separation)) < WORLD.safe_distance


@pytest.mark.parametrize(
    "solver", ["auto", "boxosqp", pytest.param("admm", marks=pytest.mark.slow)]
)
def test_solvers_match_c_osqp_with_separation_rows(team, solver):
    """The solvers against C OSQP (eps 1e-7, polished) on the same problems, separation rows
    included: snap cost within 1e-3 (the tolerance). ``auto`` is the interior point here; BoxOSQP
    and ADMM get 4000 iterations (C OSQP needs about 3700 on the swerving robot)."""
    st = Static(tuple([DT] * STEPS), qp.SmoothOptions(), qp.SolverOptions(), qp.WorldModel(), 3)
    pb = problem(st, team)
    assert pb.rows.normal.shape[2] == 2 * 2  # both neighbours, two intervals per sample
    ref = osqp_solve(pb, eps=1e-7, max_iter=50000, polish=True)
    assert ref.solved.all()
    j_ref = snap_cost_of(st.qp, coefficients(pb, ref.xi))
    kw = {} if solver == "auto" else {"solver": solver, "max_iter": 4000}
    tr = qp.smooth(team, DT, world=WORLD, **kw)
    assert bool(jnp.all(tr.status.converged)), tr.status.reason
    np.testing.assert_allclose(snap_cost_of(st.qp, np.asarray(tr.coeffs)), j_ref, rtol=1e-3)


def test_polygon_projection_matches_a_general_solver():
    from scipy.optimize import linprog, minimize

    rng = np.random.default_rng(0)
    b = 12
    lo = rng.uniform(-1, 0, (b, 2))
    hi = lo + rng.uniform(0.5, 2, (b, 2))
    ang = rng.uniform(0, 2 * np.pi, (b, 3))
    a = np.stack([np.cos(ang), np.sin(ang)], -1)
    off = np.einsum("bld,bd->bl", a, (lo + hi) / 2) - rng.uniform(0.0, 0.5, (b, 3))
    valid = rng.uniform(size=(b, 3)) < 0.8
    v = rng.normal(0, 1.5, (b, 2))
    lines = polygon.lines(*(jnp.asarray(x) for x in (lo, hi, a, off, valid)))
    w, lam = polygon.project(jnp.asarray(v), *lines)
    d = rng.normal(size=(b, 2))
    supp = np.asarray(polygon.support(jnp.asarray(d), *lines))
    am, cm, vm = (np.asarray(x) for x in lines)
    for i in range(b):
        cons = [{"type": "ineq", "fun": lambda u, k=k, i=i: am[i, k] @ u - cm[i, k]}
                for k in range(am.shape[1]) if vm[i, k]]  # fmt: skip
        ref = minimize(lambda u, i=i: np.sum((u - v[i]) ** 2), (lo[i] + hi[i]) / 2,
                       constraints=cons, method="SLSQP", options={"ftol": 1e-12})  # fmt: skip
        np.testing.assert_allclose(np.asarray(w[i]), ref.x, atol=1e-4)
        # KKT of the projection: w - v = sum lam_c A_c with lam >= 0.
        np.testing.assert_allclose(np.asarray(w[i] - v[i]), np.asarray(lam[i]) @ am[i], atol=1e-5)
        lp = linprog(-d[i], A_ub=-am[i][vm[i]], b_ub=-cm[i][vm[i]], bounds=[(None, None)] * 2)
        assert supp[i] == pytest.approx(-lp.fun, abs=1e-4)
    assert float(jnp.min(lam)) >= 0.0


def test_bernstein_action_rows_bound_the_action_between_samples():
    """For random C3 piecewise quintics (random free coefficients of the QP), the ACTION rows of
    a segment (Bernstein control points of ``acc + (damping/dt) vel``) bound the action sampled
    every 1 ms on it, and the first one equals the action at the segment start."""
    opts = qp.SmoothOptions()
    cq = Static(tuple([DT] * 10), opts, qp.SolverOptions(), qp.WorldModel(), 1).qp
    rs = cq.rows
    act = rs.kind == RowKind.ACTION
    rng = np.random.default_rng(0)
    x = rng.normal(size=(20, cq.num_vars)) @ cq.x_xi.T  # [20, C]: continuity holds
    ctrl = x @ rs.eval[act].T  # control points, physical units
    tr = qp.Trajectory(jnp.asarray(x.reshape(20, 10, 6, 1)), jnp.full((20, 10), DT), status=None)
    t = np.arange(0, 1001) * 1e-3
    c = WORLD.damping / WORLD.dt
    sampled = np.asarray(tr.evaluate(t, 2) + c * tr.evaluate(t, 1), np.float64)[..., 0]
    scale = np.abs(sampled).max()
    for k in range(10):
        seg = (t >= k * DT - 1e-9) & (t < (k + 1) * DT - 1e-9)
        rows = ctrl[:, k * 4 : k * 4 + 5]  # the segment's five control points
        assert np.all(np.abs(sampled[:, seg]).max(-1) <= np.abs(rows).max(-1) + 1e-5 * scale)
        np.testing.assert_allclose(rows[:, 0], sampled[:, np.argmax(seg)], atol=1e-5 * scale)


def test_certificate_is_a_lower_bound_of_the_continuous_distance(plan):
    """Perturbed plans (random C3 perturbations, so still piecewise quintics with continuous
    derivatives): the certified distance is below the distance sampled every 0.1 ms, and within
    2 mm of it."""
    rng = np.random.default_rng(1)
    cq = Static(tuple([DT] * STEPS), qp.SmoothOptions(), qp.SolverOptions(), qp.WorldModel(), 1).qp
    coeffs = np.asarray(plan.coeffs, np.float64)  # [3, K, 6, 2]
    durations = np.full(STEPS, DT)
    for _ in range(3):
        bump = np.einsum("cn,ran->rac", cq.x_xi, rng.normal(0, 0.5, (3, 2, cq.num_vars)))
        noisy = coeffs + bump.reshape(3, 2, STEPS, 6).transpose(0, 2, 3, 1)
        lower, grid = separation.certify(jnp.asarray(noisy[None], jnp.float32), durations, 0.01)
        tr = qp.Trajectory(jnp.asarray(noisy), jnp.full((3, STEPS), DT), status=None)
        fine = float(qp.min_pairwise_distance(tr, interval=1e-4))
        assert float(jnp.min(lower)) <= fine + 1e-6  # a lower bound
        assert fine <= float(jnp.min(grid)) + 1e-6  # the grid misses the minimum ...
        assert float(jnp.min(lower)) >= fine - 2e-3  # ... the bound is not loose


@pytest.mark.parametrize(
    "kwargs,name",
    [
        (dict(separation_margin=-0.01), "separation_margin"),
        (dict(speed_limit=1.5), "speed_limit"),
        (dict(accel_limit=2.0), "accel_limit"),
        (dict(dynamics=False), "separation=True needs dynamics"),
        (dict(separation_range=0.2), "separation_range"),
        (dict(world=EnvParams(damping=1.5)), "damping"),
    ],
)
def test_options_that_contradict_the_world_raise_value_error(team, kwargs, name):
    args = dict(world=WORLD)
    args.update(kwargs)
    with pytest.raises(ValueError, match=name):
        qp.smooth(team, DT, **args)


def test_bad_world_type_and_traced_world(team):
    with pytest.raises(TypeError, match="world"):
        qp.smooth(team, DT, world={"dt": 0.1})
    with pytest.raises(ValueError, match="world.max_accel must be concrete"):
        jax.jit(lambda a: qp.smooth(team, DT, world=EnvParams(max_accel=a)).coeffs)(1.0)
