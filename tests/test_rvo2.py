"""The RVO2 port against RVO2 itself (the ``pyrvo`` binding): step-for-step velocities,
free-running trajectories, neighbour limits, bit-for-bit parity without FMA, the symmetric-swap
deadlock, and world-mode tracking of RVO2's velocity. Skipped as a whole without ``pyrvo``; the
tests that need no RVO2 are in ``test_orca.py``."""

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

from envs import EnvParams, MultiRobotEnv, obs_dim, scenarios
from masac_jax.baselines import rvo2
from masac_jax.baselines.orca import ORCAController, world_config
from masac_jax.baselines.rvo2 import ORCAConfig, orca_velocities, rollout_holonomic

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
from masac_jax.baselines.rvo2 import ORCAConfig, orca_solve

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
    return float(jnp.max(jnp.where(valid, rvo2._det(dirs, points - v[None]), -jnp.inf)))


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
        sol = rvo2.orca_solve(pos, vel, pref, cfg)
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


def test_exactly_symmetric_swap_jams_like_rvo2():
    """RVO2 itself deadlocks the exact 4-robot circle swap, along the same trajectory."""
    swap = ORCAConfig(time_horizon=0.5)
    starts, goals = scenarios.circle_swap(num_robots=4)
    traj = rollout_holonomic(starts, goals, swap, num_steps=200)
    ref = _rvo_rollout(swap, starts, goals, 200)
    np.testing.assert_allclose(np.asarray(traj.pos), ref, atol=ATOL)


def test_world_controller_tracks_rvo2_velocity_where_reachable():
    """From rest, where RVO2's velocity is within one step's reach, the world gets it."""
    params = EnvParams(num_robots=3)
    cfg = world_config(params)
    starts, goals = scenarios.crossing()
    _, state = MultiRobotEnv().reset_to(starts, goals, EnvParams(num_robots=3))
    obs = jnp.ones((3, obs_dim(params)))
    a = jax.jit(ORCAController(params).controller)(jax.random.key(0), obs, state)
    sim = _sim(cfg, np.asarray(state.pos))
    _rvo_step(sim, _pref(state.pos, state.goal, cfg))
    v_orca = _state(sim)[1]
    new_vel = np.asarray(a) * params.max_accel * params.dt  # the world's update from rest
    reach = np.abs(v_orca) <= params.max_accel * params.dt
    assert reach.any()
    np.testing.assert_allclose(new_vel[reach], v_orca[reach], atol=1e-5)
