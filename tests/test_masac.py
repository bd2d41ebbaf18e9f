"""MASAC learner and trainer: losses, shapes, determinism, compile count, vmapped hparams."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import EnvParams, MultiRobotEnv
from masac_jax.algorithm import make_masac
from masac_jax.buffer import Transition, buffer_add, buffer_init, buffer_sample
from masac_jax.config import PRESETS, TrainConfig, config_from_dict, config_to_dict
from masac_jax.losses import make_losses
from masac_jax.train import make_train

TINY = TrainConfig(
    num_envs=4,
    total_env_steps=4 * 40 + 64,
    warmup_env_steps=64,
    iters_per_chunk=20,
    buffer_size=512,
    batch_size=32,
    actor_hidden=(16,),
    critic_hidden=(16, 16),
    eval_episodes=4,
)


def _batch(key, config=TINY, b=8):
    env = MultiRobotEnv()
    p = config.env
    ks = jax.random.split(key, 4)
    obs, st = env.reset_batch(ks[0], p, b)
    a = jax.random.uniform(ks[1], (b, p.num_robots, 2), minval=-1, maxval=1)
    obs2, st2, r, te, tr, info = env.step_batch(ks[2], st, a, p)
    gs = jax.vmap(env.global_state, (0, None))
    return Transition(gs(st, p), obs, a, r, gs(st2, p), obs2, te)


def test_presets_paper_matches_table_ii():
    p = PRESETS["paper"]
    assert (p.alpha_init, p.lr_actor, p.lr_critic, p.tau, p.batch_size) == (
        0.01,
        1e-3,
        1e-3,
        0.005,
        2048,
    )
    assert p.total_env_steps == 50_000 * 50 and p.warmup_env_steps == 1_000 * 50
    assert p.buffer_size == 1_000_000 and p.env.episode_length == 50
    assert (p.steps_per_iter, p.updates_per_iter, p.actor_delay) == (50, 50, 1)
    assert p.actor_hidden == (500, 128) and p.critic_hidden == (1024, 512, 300)
    assert p.entropy_target == -2.0
    assert p.env == EnvParams()  # the paper's reward and observation


def test_config_roundtrip_and_validation():
    for cfg in PRESETS.values():
        assert config_from_dict(config_to_dict(cfg)) == cfg
    bad = {
        "batch_size": 0,
        "tau": 1.5,
        "gamma": 1.0,
        "critic_mode": "joint",
        "actor_hidden": (),
        "alpha_init": 0.0,
    }
    for name, value in bad.items():
        with pytest.raises(ValueError, match=name):
            make_train(dataclasses.replace(TINY, **{name: value}))
    with pytest.raises(ValueError, match="num_robots"):
        make_train(dataclasses.replace(TINY, env=EnvParams(num_robots=0)))


def test_buffer_ring_and_sampling():
    example = Transition(
        jnp.zeros(3),
        jnp.zeros((2, 4)),
        jnp.zeros((2, 2)),
        jnp.zeros(2),
        jnp.zeros(3),
        jnp.zeros((2, 4)),
        jnp.zeros((), bool),
    )
    buf = buffer_init(example, 6)
    for i in range(4):  # 4 writes of 2 -> wraps once
        batch = jax.tree.map(lambda x, i=i: jnp.full((2,) + x.shape, i, x.dtype), example)
        buf = buffer_add(buf, batch)
    assert int(buf.size) == 6 and int(buf.ptr) == 2
    assert buf.data.reward[:, 0].tolist() == [3, 3, 1, 1, 2, 2]
    s = buffer_sample(buf, jax.random.PRNGKey(0), 64)
    assert set(np.unique(s.reward).tolist()) <= {1.0, 2.0, 3.0}


@pytest.mark.parametrize("mode", ["per_robot", "ego", "team"])
def test_critic_target_bootstraps_truncation_not_termination(mode):
    cfg = dataclasses.replace(TINY, critic_mode=mode)
    env = MultiRobotEnv()
    algo = make_masac(cfg, env.obs_dim(cfg.env), env.global_state_dim(cfg.env))
    st = algo.init(jax.random.PRNGKey(0), cfg.default_hparams())
    critic_loss, _, _ = make_losses(algo.network, mode, -2.0)
    batch = _batch(jax.random.PRNGKey(1))
    other_target = jax.tree.map(lambda x: x + 0.5, st.target_critic_params)
    hp = cfg.default_hparams()
    args = (st.actor_params, st.log_alpha)

    def loss(target, terminated):
        b = batch.replace(terminated=jnp.full_like(batch.terminated, terminated))
        return critic_loss(st.critic_params, target, *args, b, jax.random.PRNGKey(2), hp)[0]

    # A true terminal ignores the next state's value; a truncation (terminated False) uses it.
    assert jnp.allclose(loss(st.target_critic_params, True), loss(other_target, True))
    assert not jnp.allclose(loss(st.target_critic_params, False), loss(other_target, False))


@pytest.mark.parametrize("mode", ["per_robot", "ego"])
def test_actor_loss_replaces_only_own_action(mode):
    """Robot i's actor gradient must not depend on its own stored action (it is replaced)."""
    cfg = dataclasses.replace(TINY, critic_mode=mode)
    env = MultiRobotEnv()
    algo = make_masac(cfg, env.obs_dim(cfg.env), env.global_state_dim(cfg.env))
    st = algo.init(jax.random.PRNGKey(0), cfg.default_hparams())
    _, actor_loss, _ = make_losses(algo.network, mode, -2.0)
    batch = _batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(3)

    def grad_of_actor(i, action):
        g = jax.grad(
            lambda p: actor_loss(
                p, st.critic_params, st.log_alpha, batch.replace(action=action), key
            )[0]
        )(st.actor_params)
        return jax.tree.map(lambda x: x[i], g)

    moved = batch.action.at[:, 0].set(-batch.action[:, 0])
    same = jax.tree.map(
        lambda a, b: jnp.allclose(a, b, atol=1e-6),
        grad_of_actor(0, batch.action),
        grad_of_actor(0, moved),
    )
    assert all(jax.tree.leaves(same))
    diff = jax.tree.map(
        lambda a, b: jnp.allclose(a, b, atol=1e-6),
        grad_of_actor(1, batch.action),
        grad_of_actor(1, moved),
    )
    assert not all(jax.tree.leaves(diff))


@pytest.fixture(scope="module")
def tiny_run():
    tr = make_train(TINY)
    hp = TINY.default_hparams()
    train = jax.jit(tr.train)
    return tr, hp, train


def test_train_shapes_finite_and_deterministic(tiny_run):
    tr, hp, train = tiny_run
    s1, m1 = train(jax.random.PRNGKey(0), hp)
    s2, m2 = train(jax.random.PRNGKey(0), hp)
    s3, _ = train(jax.random.PRNGKey(1), hp)
    assert m1["return"].shape == (TINY.num_chunks,)
    assert m1["alpha"].shape == (TINY.num_chunks, 3)
    for leaf in jax.tree.leaves(m1):
        assert np.all(np.isfinite(leaf))
    assert int(s1.env_steps) == TINY.warmup_iters * 4 + TINY.num_iters * 4
    assert int(s1.algo.updates) == TINY.num_iters * TINY.updates_per_iter
    same = jax.tree.map(
        lambda a, b: np.array_equal(a, b), s1.algo.actor_params, s2.algo.actor_params
    )
    assert all(jax.tree.leaves(same))
    differ = jax.tree.map(
        lambda a, b: np.array_equal(a, b), s1.algo.actor_params, s3.algo.actor_params
    )
    assert not any(jax.tree.leaves(differ))
    assert not np.array_equal(s1.buffer.data.obs, s3.buffer.data.obs)


def test_vmap_over_seeds_and_alpha_init(tiny_run):
    tr, hp, _ = tiny_run
    alphas = jnp.array([0.01, 0.05, 0.1, 0.2])
    hps = jax.tree.map(lambda v: jnp.broadcast_to(v, (4,)), hp).replace(alpha_init=alphas)
    keys = jax.vmap(jax.random.PRNGKey)(jnp.arange(4))
    init = jax.jit(jax.vmap(tr.init))(keys, hps)
    assert np.allclose(np.exp(init.algo.log_alpha), alphas[:, None], rtol=1e-6)
    states, metrics = jax.jit(jax.vmap(tr.train))(keys, hps)
    assert metrics["alpha"].shape == (4, TINY.num_chunks, 3)
    # Seed/alpha 0 of the vmapped program equals the unbatched run.
    single, _ = jax.jit(tr.train)(keys[0], jax.tree.map(lambda v: v[0], hps))
    close = jax.tree.map(
        lambda a, b: np.allclose(a[0], b, atol=1e-5),
        states.algo.actor_params,
        single.algo.actor_params,
    )
    assert all(jax.tree.leaves(close))


def test_chunk_compiles_once(tiny_run):
    tr, hp, _ = tiny_run
    traces = []

    def chunk(ts, hp):
        traces.append(1)
        return tr.chunk(ts, hp)

    f = jax.jit(chunk)
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
    ts, _ = f(ts, hp)
    ts, _ = f(ts, hp.replace(alpha_init=jnp.float32(0.3)))
    assert len(traces) == 1


def test_evaluate_runs_and_uses_deterministic_policy(tiny_run):
    tr, hp, _ = tiny_run
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
    ev = jax.jit(tr.evaluate)(ts)
    ev2 = jax.jit(tr.evaluate)(ts)
    assert set(ev) >= {
        "success",
        "collisions",
        "collision_episode",
        "total_distance",
        "total_time",
        "total_reward",
        "min_distance",
    }
    assert all(float(ev[k]) == float(ev2[k]) for k in ev)


def test_ego_critic_is_robot_permutation_equivariant():
    """Q_i of the ego critic depends on which robot is i, not on the robots' order."""
    cfg = dataclasses.replace(TINY, critic_mode="ego")
    env = MultiRobotEnv()
    algo = make_masac(cfg, env.obs_dim(cfg.env), env.global_state_dim(cfg.env))
    st = algo.init(jax.random.PRNGKey(0), cfg.default_hparams())
    b = _batch(jax.random.PRNGKey(1))
    net = algo.network
    q = net.q_all(st.critic_params, b.gstate, b.obs, b.action)  # [2, B, N]
    perm = jnp.array([1, 2, 0])  # a cyclic relabelling keeps every robot's ego ordering
    gs = b.gstate.reshape(b.gstate.shape[0], -1, 3, 2)[:, :, perm].reshape(b.gstate.shape)
    qp = net.q_all(st.critic_params, gs, b.obs[:, perm], b.action[:, perm])
    assert np.allclose(qp, q[..., perm], atol=1e-5)
    for i in range(3):
        assert np.allclose(
            net.q_of(st.critic_params, b.gstate, b.obs, b.action, i), q[..., i], atol=1e-6
        )


@pytest.mark.slow
def test_learns_single_robot_navigation():
    """End to end: one robot learns to reach random goals (measured ~100% after 12k updates)."""
    cfg = dataclasses.replace(
        PRESETS["cpu"],
        env=EnvParams(num_robots=1),
        actor_hidden=(64, 64),
        critic_hidden=(64, 64),
        num_envs=16,
        updates_per_iter=4,
        iters_per_chunk=250,
        total_env_steps=10_000 + 16 * 250 * 12,
        eval_episodes=100,
    )
    tr = make_train(cfg)
    hp = cfg.default_hparams()
    ts = jax.jit(tr.warmup)(jax.jit(tr.init)(jax.random.PRNGKey(0), hp), hp)
    before = float(jax.jit(tr.evaluate)(ts)["success"])
    chunk = jax.jit(tr.chunk)
    for _ in range(cfg.num_chunks):
        ts, m = chunk(ts, hp)
    after = jax.jit(tr.evaluate)(ts)
    assert before < 0.3
    assert float(after["success"]) >= 0.9, after
