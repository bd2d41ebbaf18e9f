"""ORCA without RVO2: holonomic behaviour, the symmetric-swap deadlock and its symmetry breaking,
the world adapter (rolled out by ``masac_jax.evaluate.rollout``), batching, bad input, and a pure
core that needs no world. Parity with RVO2 itself is in ``test_rvo2.py`` (needs ``pyrvo``)."""

from __future__ import annotations

import math
import subprocess
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import EnvParams, MultiRobotEnv, obs_dim, scenarios
from masac_jax.baselines.orca import WORLD_TUNED, ORCAController, world_config
from masac_jax.baselines.rvo2 import ORCAConfig, rollout_holonomic
from masac_jax.evaluate import rollout

ROOT = Path(__file__).resolve().parents[1]


def test_rvo2_core_imports_without_the_world():
    code = (
        "import sys; import masac_jax.baselines.rvo2 as r; "
        "print(sorted(m for m in sys.modules if m.split('.')[0] in ('envs', 'qp')))"
    )
    out = subprocess.run(
        [sys.executable, "-c", code], cwd=ROOT, capture_output=True, text=True, check=True
    )
    assert out.stdout.strip() == "[]"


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


def test_exactly_symmetric_swap_deadlocks():
    """Known ORCA behaviour: the exact 4-robot circle swap jams in a ring and stops (RVO2 does
    the same along the same trajectory: ``test_rvo2.py``)."""
    starts, goals = scenarios.circle_swap(num_robots=4)
    traj = rollout_holonomic(starts, goals, SWAP, num_steps=200)
    assert _arrival(traj, goals) == -1
    speed = np.linalg.norm(np.asarray(traj.vel[-20:]), axis=-1)
    assert speed.max() < 1e-3  # stopped, not slow
    d_goal = np.linalg.norm(np.asarray(traj.pos[-1] - goals), axis=-1)
    assert d_goal.min() > 0.5  # stuck near the centre, goals 1.6 m from the starts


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
    ctrl = ORCAController(PARAMS3)
    starts, goals = scenarios.crossing()
    _, state = MultiRobotEnv().reset_to(starts, goals, EnvParams(num_robots=3))
    obs = jnp.ones((3, obs_dim(PARAMS3)))
    a = jax.jit(ctrl.controller)(jax.random.key(0), obs, state)
    assert a.shape == (3, 2) and bool(jnp.all(jnp.abs(a) <= 1.0))
    # Perfect sensing: the observation is ignored.
    b = jax.jit(ctrl.controller)(jax.random.key(1), jnp.zeros_like(obs), state)
    np.testing.assert_array_equal(a, b)
    # Called with another world, the same ORCA velocity is tracked with that world's law: from
    # rest the action is v_orca / (dt max_accel), so four times the acceleration scale quarters it.
    other = EnvParams(num_robots=3, max_accel=4.0)
    c = jax.jit(ctrl)(jax.random.key(0), obs, state, other)
    free = np.abs(np.asarray(a)) < 1.0
    assert free.any()
    np.testing.assert_allclose(np.asarray(c)[free], np.asarray(a)[free] / 4, atol=1e-6)


def _world_batch(ctrl, starts, goals, steps):
    def one(s, g):
        return rollout(ctrl.controller, s, g, PARAMS3, jax.random.PRNGKey(0), steps)

    return jax.jit(jax.vmap(one))(starts, goals)


def test_world_mode_crossing_and_random_scenes_reach_goals_without_collisions():
    scenes = [scenarios.crossing()] + [scenarios.random(jax.random.key(s), 3) for s in range(7)]
    starts, goals = (jnp.stack(x) for x in zip(*scenes, strict=True))
    r = _world_batch(ORCAController(PARAMS3, **WORLD_TUNED), starts, goals, 100)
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
    kw = {k: v for k, v in WORLD_TUNED.items() if k != "symmetry_breaking"}
    r = _world_batch(ORCAController(PARAMS3, **kw), cs[None], cg[None], 100)
    assert not bool(np.asarray(r.reached).any())
    pos = np.asarray(r.pos[0])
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
    with pytest.raises(ValueError, match="num_steps must be an int >= 0"):
        rollout_holonomic(*scenarios.crossing(), ORCAConfig(), -1)
    with pytest.raises(TypeError, match="max_neighbors"):
        ORCAConfig(max_neighbors=2.5)
