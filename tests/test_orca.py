"""ORCA: parity with RVO2 (through the ``pyrvo`` binding), the symmetric-swap deadlock and its
symmetry breaking, world mode, batching, and bad input."""

from __future__ import annotations

import math
import os
import pathlib
import platform
import subprocess
import sys

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import EnvParams, EnvState, obs_dim, scenarios
from masac_jax import orca
from masac_jax.orca import (
    ORCAConfig,
    ORCAController,
    orca_velocities,
    rollout_holonomic,
    rollout_world,
    world_config,
)

pyrvo = pytest.importorskip("pyrvo")

ATOL = 1e-4


# --------------------------------------------------------------------------- RVO2 helpers
def _sim(cfg: ORCAConfig, starts, vels=None) -> pyrvo.RVOSimulator:
    """An RVO2 simulator with ``cfg``'s parameters (no obstacles) and agents at ``starts``."""
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(cfg.time_step)
    n = len(starts)
    dist = 1e6 if math.isinf(cfg.neighbor_dist) else cfg.neighbor_dist
    max_nbrs = n if cfg.max_neighbors is None else cfg.max_neighbors
    th = cfg.time_horizon
    sim.set_agent_defaults(dist, max_nbrs, th, th, cfg.radius, cfg.max_speed)
    for i, p in enumerate(np.asarray(starts, np.float64)):
        sim.add_agent((float(p[0]), float(p[1])))
        if vels is not None:
            sim.set_agent_velocity(i, (float(vels[i][0]), float(vels[i][1])))
    return sim


def _state(sim) -> tuple[np.ndarray, np.ndarray]:
    n = sim.get_num_agents()
    pos = np.array([sim.get_agent_position(i).to_tuple() for i in range(n)], np.float32)
    vel = np.array([sim.get_agent_velocity(i).to_tuple() for i in range(n)], np.float32)
    return pos, vel


def _rvo_step(sim, pref) -> None:
    for i, v in enumerate(np.asarray(pref, np.float64)):
        sim.set_agent_pref_velocity(i, (float(v[0]), float(v[1])))
    sim.do_step()


def _pref(pos, goals, cfg: ORCAConfig) -> np.ndarray:
    """RVO2's example preferred velocity in numpy float32 (no symmetry breaking)."""
    d = (np.asarray(goals, np.float32) - np.asarray(pos, np.float32)) * np.float32(cfg.goal_gain)
    s = np.float32(cfg.preferred_speed)
    n = np.sqrt((d * d).sum(-1, keepdims=True))
    return np.where(n > s, d * (np.float32(1) / n) * s, d).astype(np.float32)


def _synced_error(cfg: ORCAConfig, starts, goals, steps: int) -> float:
    """Steps RVO2 and, from each RVO2 state, this port; the largest new-velocity difference."""
    sim = _sim(cfg, starts)
    goals = np.asarray(goals, np.float32)
    worst = 0.0
    for _ in range(steps):
        pos, vel = _state(sim)
        pref = _pref(pos, goals, cfg)
        _rvo_step(sim, pref)
        ours = np.asarray(orca_velocities(pos, vel, pref, cfg))
        worst = max(worst, float(np.abs(_state(sim)[1] - ours).max()))
    return worst


def _rvo_rollout(cfg: ORCAConfig, starts, goals, steps: int) -> np.ndarray:
    """Free-running RVO2 positions ``[steps + 1, N, 2]`` with this module's preferred velocity."""
    sim = _sim(cfg, starts)
    goals = np.asarray(goals, np.float32)
    out = [_state(sim)[0]]
    for _ in range(steps):
        _rvo_step(sim, _pref(out[-1], goals, cfg))
        out.append(_state(sim)[0])
    return np.stack(out)


# --------------------------------------------------------------------------- parity
CFG = ORCAConfig()  # radius 0.15, max_speed 1, time_horizon 2, time_step 0.1, all neighbours


@pytest.mark.parametrize("n", [4, 6])
def test_holonomic_velocities_match_rvo2_random_and_circle_swap(n):
    scenes = [scenarios.random(jax.random.key(n), n)]
    scenes += [
        scenarios.circle_swap(num_robots=n),
        scenarios.circle_swap(jax.random.key(7), num_robots=n, jitter=0.05),
    ]
    for starts, goals in scenes:
        assert _synced_error(CFG, starts, goals, 30) < ATOL


def test_holonomic_rollout_matches_rvo2_free_running():
    """Both simulators run on their own for 50 steps; the trajectories stay together."""
    cfg = ORCAConfig(time_horizon=0.5)
    for starts, goals in (
        scenarios.random(jax.random.key(2), 4),
        scenarios.circle_swap(jax.random.key(3), num_robots=4, jitter=0.05),
    ):
        ours = np.asarray(rollout_holonomic(starts, goals, cfg, num_steps=50).pos)
        np.testing.assert_allclose(ours, _rvo_rollout(cfg, starts, goals, 50), atol=ATOL)
        d0 = np.linalg.norm(ours[0] - np.asarray(goals), axis=-1)
        assert (np.linalg.norm(ours[-1] - np.asarray(goals), axis=-1) < 0.2 * d0).all()


def test_neighbor_limits_match_rvo2():
    cfg = ORCAConfig(neighbor_dist=0.7, max_neighbors=2, time_horizon=1.0)
    starts, goals = scenarios.random(jax.random.key(5), 6, min_separation=0.3)
    assert _synced_error(cfg, starts, goals, 30) < ATOL


_BITWISE_SCRIPT = """
import math, sys
import numpy as np
import pyrvo
from masac_jax.orca import ORCAConfig, orca_solve

rng = np.random.default_rng(int(sys.argv[1]))
configs = [
    ORCAConfig(time_horizon=1.0),
    ORCAConfig(time_horizon=0.5, max_speed=0.4, max_neighbors=3, neighbor_dist=0.8),
]
worst, fallbacks = 0.0, 0
for k in range(int(sys.argv[2])):
    n, cfg = 6, configs[k % 2]
    pos = rng.uniform(-0.6, 0.6, (n, 2)).astype(np.float32)
    vel = rng.normal(0, 0.5, (n, 2)).astype(np.float32)
    pref = rng.normal(0, 0.7, (n, 2)).astype(np.float32)
    sim = pyrvo.RVOSimulator()
    sim.set_time_step(cfg.time_step)
    sim.set_agent_defaults(1e6 if math.isinf(cfg.neighbor_dist) else cfg.neighbor_dist,
                           n if cfg.max_neighbors is None else cfg.max_neighbors,
                           cfg.time_horizon, cfg.time_horizon, cfg.radius, cfg.max_speed)
    for i in range(n):
        sim.add_agent((float(pos[i, 0]), float(pos[i, 1])))
        sim.set_agent_velocity(i, (float(vel[i, 0]), float(vel[i, 1])))
        sim.set_agent_pref_velocity(i, (float(pref[i, 0]), float(pref[i, 1])))
    sim.do_step()
    ref = np.array([sim.get_agent_velocity(i).to_tuple() for i in range(n)], np.float32)
    sol = orca_solve(pos, vel, pref, cfg)
    worst = max(worst, float(np.abs(np.asarray(sol.velocity) - ref).max()))
    fallbacks += int(np.asarray(sol.infeasible).sum())
print(worst, fallbacks)
"""


@pytest.mark.skipif(platform.machine() not in ("x86_64", "AMD64"), reason="x86 ISA flag")
def test_bitwise_rvo2_without_fma_on_hard_states():
    """With XLA kept from fusing multiply-adds (no FMA in the ISA), the jitted port is RVO2 bit
    for bit on crowded states with random velocities: overlaps, neighbour limits, and the
    linearProgram3 fallback."""
    env = dict(os.environ, XLA_FLAGS="--xla_cpu_max_isa=AVX", JAX_PLATFORMS="cpu")
    root = pathlib.Path(__file__).resolve().parents[1]
    out = subprocess.run(
        [sys.executable, "-c", _BITWISE_SCRIPT, "0", "60"],
        env=env,
        cwd=root,
        capture_output=True,
        text=True,
        timeout=300,
    )
    assert out.returncode == 0, out.stderr[-2000:]
    worst, fallbacks = out.stdout.split()[-2:]
    assert float(worst) == 0.0
    assert int(fallbacks) > 10  # linearProgram3 was exercised


def _penetration(v, dirs, points, valid) -> float:
    """linearProgram3's objective: the largest signed distance into the active half-planes."""
    return float(jnp.max(jnp.where(valid, orca._det(dirs, points - v[None]), -jnp.inf)))


def test_jitted_hard_states_match_rvo2():
    """With XLA's default multiply-add contraction (ulp differences), feasible robots match RVO2
    to ATOL; where linearProgram3's minimax vertex is ill-conditioned the velocity can move by up
    to ~1e-3 (3 of 300 random states) while its largest penetration stays equal."""
    cfg = ORCAConfig(time_horizon=1.0)
    rng = np.random.default_rng(2)
    fallbacks = 0
    for _ in range(20):
        pos = rng.uniform(-0.5, 0.5, (5, 2)).astype(np.float32)
        vel = rng.normal(0, 0.5, (5, 2)).astype(np.float32)
        pref = rng.normal(0, 0.7, (5, 2)).astype(np.float32)
        sim = _sim(cfg, pos, vel)
        _rvo_step(sim, pref)
        ref = _state(sim)[1]
        sol = orca.orca_solve(pos, vel, pref, cfg)
        ours = np.asarray(sol.velocity)
        for i in range(5):
            if not bool(sol.infeasible[i]):
                np.testing.assert_allclose(ours[i], ref[i], atol=ATOL)
                continue
            fallbacks += 1
            args = (sol.directions[i], sol.points[i], sol.valid[i])
            assert abs(_penetration(ours[i], *args) - _penetration(ref[i], *args)) < 1e-5
            np.testing.assert_allclose(ours[i], ref[i], atol=1e-2)
    assert fallbacks > 0


def test_lone_robot_goes_straight_at_capped_speed():
    cfg = ORCAConfig(max_speed=0.5)
    traj = rollout_holonomic(jnp.array([[0.0, 0.0]]), jnp.array([[1.0, 0.0]]), cfg, 5)
    np.testing.assert_allclose(np.asarray(traj.vel[1:]), [[[0.5, 0.0]]] * 5, atol=1e-6)


# --------------------------------------------------------------------------- deadlock
SWAP = ORCAConfig(time_horizon=0.5)


def _arrival(traj, goals, radius=0.1) -> int:
    d = np.linalg.norm(np.asarray(traj.pos) - np.asarray(goals), axis=-1)
    ok = (d < radius).all(axis=1)
    return int(np.argmax(ok)) if ok.any() else -1


def test_exactly_symmetric_swap_deadlocks_like_rvo2():
    """Known ORCA behaviour: the exact 4-robot circle swap jams in a ring and stops."""
    starts, goals = scenarios.circle_swap(num_robots=4)
    traj = rollout_holonomic(starts, goals, SWAP, num_steps=200)
    assert _arrival(traj, goals) == -1
    speed = np.linalg.norm(np.asarray(traj.vel[-20:]), axis=-1)
    assert speed.max() < 1e-3  # stopped, not slow
    d_goal = np.linalg.norm(np.asarray(traj.pos[-1] - goals), axis=-1)
    assert d_goal.min() > 0.5  # stuck near the centre, goals 1.6 m from the starts
    ref = _rvo_rollout(SWAP, starts, goals, 200)  # RVO2 itself deadlocks the same way
    np.testing.assert_allclose(np.asarray(traj.pos), ref, atol=ATOL)


@pytest.mark.parametrize(
    "mode,eps",
    [("right", 1e-3), ("random", 1e-2)],
)
def test_symmetry_breaking_resolves_the_swap(mode, eps):
    cfg = ORCAConfig(time_horizon=0.5, symmetry_breaking=eps, symmetry_mode=mode)
    starts, goals = scenarios.circle_swap(num_robots=4)
    traj = rollout_holonomic(starts, goals, cfg, num_steps=200, key=jax.random.key(0))
    assert 0 < _arrival(traj, goals) < 200
    pos = np.asarray(traj.pos)
    d = np.linalg.norm(pos[:, :, None] - pos[:, None], axis=-1) + 9 * np.eye(4)
    assert d.min() >= 2 * cfg.radius - 1e-3  # holonomic ORCA keeps them apart


# --------------------------------------------------------------------------- world mode
PARAMS3 = EnvParams(num_robots=3)


def test_world_config_and_controller_interface():
    cfg = world_config(PARAMS3)
    assert cfg.radius == pytest.approx(0.15) and cfg.max_speed == pytest.approx(0.4)
    assert cfg.time_step == pytest.approx(0.1)
    assert world_config(PARAMS3, margin=0.02).radius == pytest.approx(0.17)
    ctrl = jax.jit(ORCAController(PARAMS3))
    starts, goals = scenarios.crossing()
    state = EnvState(pos=starts, vel=jnp.zeros_like(starts), goal=goals, time=jnp.array(0))
    obs = jnp.ones((3, obs_dim(PARAMS3)))
    a = ctrl(jax.random.key(0), obs, state, PARAMS3)
    assert a.shape == (3, 2) and bool(jnp.all(jnp.abs(a) <= 1.0))
    # Perfect sensing: the observation is ignored.
    np.testing.assert_array_equal(a, ctrl(jax.random.key(1), jnp.zeros_like(obs), state, PARAMS3))
    # Tracking: where RVO2's velocity is within one step's reach from rest, the world gets it.
    pref = _pref(state.pos, state.goal, cfg)
    sim = _sim(cfg, np.asarray(state.pos))
    _rvo_step(sim, pref)
    v_orca = _state(sim)[1]
    new_vel = np.asarray(a) * PARAMS3.max_accel * PARAMS3.dt  # the world's update from rest
    reach = np.abs(v_orca) <= PARAMS3.max_accel * PARAMS3.dt
    assert reach.any()
    np.testing.assert_allclose(new_vel[reach], v_orca[reach], atol=1e-5)


WORLD = orca.WORLD_TUNED


def _world_batch(ctrl, starts, goals, steps):
    return jax.jit(jax.vmap(lambda s, g: rollout_world(ctrl, s, g, PARAMS3, steps)))(starts, goals)


def test_world_mode_crossing_and_random_scenes_reach_goals_without_collisions():
    scenes = [scenarios.crossing()] + [scenarios.random(jax.random.key(s), 3) for s in range(7)]
    starts, goals = (jnp.stack(x) for x in zip(*scenes, strict=True))
    r = _world_batch(ORCAController(PARAMS3, **WORLD), starts, goals, 100)
    success = np.asarray(r.reached).all(-1).any(-1)  # every robot at its goal at one step
    assert success.all(), success
    assert int(np.asarray(r.collision_pairs).sum()) == 0
    assert float(np.asarray(r.min_distance).min()) >= PARAMS3.safe_distance
    assert bool(jnp.all(jnp.abs(r.action) <= 1.0))


def test_world_mode_crossing_stalls_without_symmetry_breaking():
    """The crossing scene is mirror-symmetric (robots 0 and 1): without symmetry breaking they
    meet side by side, block robot 2 and creep along the axis (measured: all arrive only at
    step 298), without colliding."""
    cs, cg = scenarios.crossing()
    kw = {k: v for k, v in WORLD.items() if k != "symmetry_breaking"}
    r = jax.jit(lambda s, g: rollout_world(ORCAController(PARAMS3, **kw), s, g, PARAMS3, 100))(
        cs, cg
    )
    assert not bool(np.asarray(r.reached).any())
    pos = np.asarray(r.pos)
    np.testing.assert_allclose(pos[:, 0, 0], -pos[:, 1, 0], atol=1e-5)  # still mirrored
    assert int(np.asarray(r.collision_pairs).sum()) == 0


# --------------------------------------------------------------------------- batching
def test_vmap_over_scenes_equals_per_scene():
    cfg = ORCAConfig(time_horizon=0.5)  # the free-running parity test's compile is reused
    scenes = [scenarios.random(jax.random.key(s), 4) for s in (4, 5, 6)]
    starts, goals = (jnp.stack(x) for x in zip(*scenes, strict=True))
    batched = jax.jit(jax.vmap(lambda s, g: rollout_holonomic(s, g, cfg, num_steps=50)))(
        starts, goals
    )
    for b in range(3):
        one = rollout_holonomic(starts[b], goals[b], cfg, num_steps=50)
        np.testing.assert_allclose(np.asarray(one.pos), np.asarray(batched.pos[b]), atol=1e-5)
        np.testing.assert_allclose(np.asarray(one.vel), np.asarray(batched.vel[b]), atol=1e-5)


# --------------------------------------------------------------------------- bad input
@pytest.mark.parametrize(
    "field,value,want",
    [
        ("radius", 0.0, "> 0"),
        ("radius", -0.15, "> 0"),
        ("time_horizon", 0.0, "> 0"),
        ("time_horizon", -1.0, "> 0"),
        ("time_horizon", math.inf, "finite"),
        ("time_step", 0.0, "> 0"),
        ("max_speed", -1.0, "> 0"),
        ("max_speed", math.nan, "> 0"),
        ("neighbor_dist", 0.0, "> 0"),
        ("goal_gain", 0.0, "> 0"),
        ("pref_speed", 0.0, "> 0"),
        ("symmetry_breaking", -1e-4, ">= 0"),
        ("max_neighbors", -1, ">= 0"),
        ("symmetry_mode", "left", "right"),
    ],
)
def test_bad_config_raises_naming_the_field(field, value, want):
    with pytest.raises(ValueError, match=rf"ORCAConfig\.{field} must .*{want}"):
        ORCAConfig(**{field: value})


def test_bad_world_inputs():
    with pytest.raises(ValueError, match="radius = safe_distance / 2 \\+ margin"):
        world_config(PARAMS3, margin=-0.2)
    with pytest.raises(ValueError, match="ORCAConfig.time_horizon"):
        ORCAController(PARAMS3, time_horizon=0.0)
    with pytest.raises(ValueError, match="needs a PRNG key"):
        rollout_holonomic(
            *scenarios.crossing(), ORCAConfig(symmetry_breaking=1e-3, symmetry_mode="random"), 5
        )
    with pytest.raises(TypeError, match="max_neighbors"):
        ORCAConfig(max_neighbors=2.5)
