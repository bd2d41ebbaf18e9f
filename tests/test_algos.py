"""The learned baselines on the shared trainer: MADDPG, MATD3 and MAAC mechanics, the registry."""

from __future__ import annotations

import dataclasses

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configs import OPTIMIZED, TINY, allclose, make_batch, make_piled_batch

from masac_jax.algos import ALGORITHMS, learner_config, make_algorithm
from masac_jax.algos.common import lr_factor, make_critics
from masac_jax.algos.ddpg import exploration_std, smooth_actions
from masac_jax.algos.maac import make_maac_losses
from masac_jax.config import PRESETS
from masac_jax.evaluate import EvalCase, evaluate_case
from masac_jax.train import make_train

BASELINES = {
    "maddpg": dict(algorithm="maddpg"),
    "matd3": dict(algorithm="matd3"),
    "maac": dict(algorithm="maac", critic="attention"),
}


def _cfg(name, **kw):
    return dataclasses.replace(TINY, **BASELINES[name], **kw)


def test_registry_lists_every_learner_and_rejects_unknown_names():
    assert set(ALGORITHMS) == {"masac", "maddpg", "matd3", "maac"}
    with pytest.raises(ValueError, match="unknown algorithm 'qmix'.*maac.*maddpg.*masac.*matd3"):
        make_algorithm(dataclasses.replace(TINY, algorithm="qmix"))
    with pytest.raises(ValueError, match="critic must be 'attention'"):
        make_train(dataclasses.replace(TINY, algorithm="maac", critic="knn"))


@pytest.mark.parametrize("name", ["maddpg", "matd3"])
def test_deterministic_policy_gradient_follows_the_critic(name):
    """The actor step moves each robot's action along dQ_i/da_i: after a small step, Q of the
    new deterministic actions is higher on the same batch."""
    cfg = _cfg(name, lr_actor=1e-3)
    algo = make_algorithm(cfg)
    hp = cfg.default_hparams()
    st = jax.jit(algo.init)(jax.random.PRNGKey(0), hp)
    critics = make_critics(cfg, heads=2 if name == "matd3" else 1)
    batch = make_batch(jax.random.PRNGKey(1))
    inp = batch.critic_input()

    @jax.jit
    def q_mean(actor_params, critic_params):
        a = algo.actors.deterministic(actor_params, batch.obs)
        return critics.q_own(critic_params, inp, batch.action, a)[0].mean()

    q_of = lambda a, c: float(q_mean(a, c))

    new, m = jax.jit(algo.update)(st, batch, jax.random.PRNGKey(2), hp)
    assert q_of(new.actor_params, new.critic_params) > q_of(st.actor_params, new.critic_params)
    assert float(m["actor_loss"]) == pytest.approx(-q_of(st.actor_params, new.critic_params), 1e-4)


@pytest.mark.parametrize("name", ["masac", *BASELINES])
def test_collision_value_shifts_every_learners_target_by_gamma_times_the_value(name):
    """With every robot colliding, one update under ``collision_value = v`` equals the update
    under 0 on rewards raised by ``gamma * v``: each learner's target is ``r + gamma * v``."""
    extra = BASELINES.get(name, {})

    cfg = dataclasses.replace(TINY, **extra, collision_terminal=True)
    algo = make_algorithm(cfg)
    hp = cfg.default_hparams()
    st = jax.jit(algo.init)(jax.random.PRNGKey(0), hp)
    step = jax.jit(algo.update)

    def update(value, batch):
        return step(st, batch, jax.random.PRNGKey(2), hp.replace(collision_value=value))[0]

    piled = make_piled_batch(jax.random.PRNGKey(1))
    gamma = TINY.gamma
    want = update(jnp.float32(0.0), piled.replace(reward=piled.reward + gamma * -100.0))
    assert allclose(update(jnp.float32(-100.0), piled), want, atol=1e-5)
    assert not allclose(update(jnp.float32(0.0), piled), want, atol=1e-4)


@pytest.mark.parametrize("name", ["maddpg", "matd3"])
def test_target_actor_is_polyak_averaged(name):
    cfg = _cfg(name, tau=0.5, policy_delay=1)
    algo = make_algorithm(cfg)
    hp = cfg.default_hparams()
    st = jax.jit(algo.init)(jax.random.PRNGKey(0), hp)
    new, _ = jax.jit(algo.update)(st, make_batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2), hp)
    want = jax.tree.map(lambda a, t: 0.5 * a + 0.5 * t, new.actor_params, st.target_actor_params)
    assert allclose(new.target_actor_params, want)
    assert not allclose(new.target_actor_params, st.target_actor_params, atol=0)


def test_matd3_delays_actor_and_targets():
    cfg = _cfg("matd3", policy_delay=3)
    algo = make_algorithm(cfg)
    hp = cfg.default_hparams()
    st = jax.jit(algo.init)(jax.random.PRNGKey(0), hp)
    batch = make_batch(jax.random.PRNGKey(1))
    upd = jax.jit(algo.update)
    moved_actor = moved_target = 0
    for i in range(7):
        new, m = upd(st, batch, jax.random.PRNGKey(10 + i), hp)
        moved_actor += not allclose(new.actor_params, st.actor_params, atol=0)
        moved_target += not allclose(new.target_critic_params, st.target_critic_params, atol=0)
        st = new
    assert moved_actor == moved_target == 3  # updates 0, 3, 6 of 7
    assert int(st.actor_updates) == 3 and int(st.updates) == 7


def test_matd3_smoothing_noise_is_clipped():
    """With a smoothing std far above the clip, every target action stays within the clip of
    the target actor's action and within the action bound, and the clip is reached."""
    a = jax.random.uniform(jax.random.PRNGKey(0), (64, 3, 2), minval=-1, maxval=1)
    out = smooth_actions(a, jax.random.PRNGKey(1), std=10.0, clip=0.1)
    inside = np.clip(np.asarray(a), -0.9, 0.9) == np.asarray(a)  # away from the bound
    d = np.abs(np.asarray(out) - np.asarray(a))
    assert d.max() <= 0.1 + 1e-6 and np.abs(np.asarray(out)).max() <= 1.0
    assert np.isclose(d[inside], 0.1, atol=1e-6).mean() > 0.9  # nearly all noise was clipped
    small = smooth_actions(a, jax.random.PRNGKey(1), std=0.01, clip=0.1)
    assert 0 < np.abs(np.asarray(small) - np.asarray(a)).max() < 0.1


def test_exploration_noise_schedule_decays_linearly():
    cfg = _cfg("maddpg", explore_noise=0.4, explore_noise_final=0.1)
    total = cfg.total_env_steps
    assert float(exploration_std(cfg, jnp.int32(0))) == pytest.approx(0.4)
    assert float(exploration_std(cfg, jnp.int32(total // 2))) == pytest.approx(0.25, abs=1e-3)
    assert float(exploration_std(cfg, jnp.int32(10 * total))) == pytest.approx(0.1)


def test_learning_rate_schedule_falls_linearly_and_rejects_bad_fractions():
    cfg = dataclasses.replace(TINY, lr_final_fraction=0.2)
    total = cfg.total_updates
    assert total == cfg.num_iters * cfg.updates_per_iter > 0
    assert float(lr_factor(cfg, jnp.int32(0))) == pytest.approx(1.0)
    assert float(lr_factor(cfg, jnp.int32(total // 2))) == pytest.approx(0.6, abs=1e-6)
    assert float(lr_factor(cfg, jnp.int32(10 * total))) == pytest.approx(0.2)
    assert float(lr_factor(TINY, jnp.int32(10 * total))) == 1.0
    for bad in (0.0, -0.5, 1.5, float("nan")):
        with pytest.raises(ValueError, match=r"lr_final_fraction must be in \(0, 1\]"):
            dataclasses.replace(TINY, lr_final_fraction=bad).validate()


def test_learning_rate_cool_down_holds_the_rate_until_its_world_step_then_falls_to_the_end():
    """``lr_decay_from_env_steps``: factor 1 up to the update of that world-step, then linear to
    ``lr_final_fraction`` at ``total_updates``; a start at or past the run's end is refused."""
    half = TINY.warmup_env_steps + (TINY.total_env_steps - TINY.warmup_env_steps) // 2
    cfg = dataclasses.replace(TINY, lr_final_fraction=0.2, lr_decay_from_env_steps=half)
    start = (half - cfg.warmup_env_steps) / cfg.env_steps_per_iter * cfg.updates_per_iter
    total = cfg.total_updates
    assert 0 < start < total
    for u in (0, int(start) - 1, int(start)):
        assert float(lr_factor(cfg, jnp.int32(u))) == pytest.approx(1.0, abs=1e-6)
    mid = (start + total) / 2
    assert float(lr_factor(cfg, jnp.float32(mid))) == pytest.approx(0.6, abs=1e-5)
    assert float(lr_factor(cfg, jnp.int32(total))) == pytest.approx(0.2)
    # without the cool-down the same fraction falls over the whole run
    whole = dataclasses.replace(cfg, lr_decay_from_env_steps=0)
    assert float(lr_factor(whole, jnp.int32(int(start)))) < 0.99
    cfg.validate()
    with pytest.raises(ValueError, match=r"lr_decay_from_env_steps must be below total_env_steps"):
        dataclasses.replace(cfg, lr_decay_from_env_steps=cfg.total_env_steps).validate()
    with pytest.raises(ValueError, match=r"lr_decay_from_env_steps must be an int >= 0"):
        dataclasses.replace(cfg, lr_decay_from_env_steps=-1).validate()


@pytest.mark.parametrize("name", ["masac", "maddpg", "maac"])
def test_learning_rate_schedule_scales_every_network_step(name):
    """At the end of the schedule an update moves the critic by exactly ``lr_final_fraction``
    times the constant-rate step (Adam's direction does not depend on the rate) and the actor by
    that share of its step size; MASAC's temperature keeps its constant rate."""
    extra = {} if name == "masac" else dict(BASELINES[name], policy_delay=1)
    steps = {}
    for frac in (1.0, 0.25):
        cfg = dataclasses.replace(TINY, lr_final_fraction=frac, **extra)
        algo = make_algorithm(cfg)
        hp = cfg.default_hparams()
        st = jax.jit(algo.init)(jax.random.PRNGKey(0), hp)
        st = st.replace(updates=jnp.int32(cfg.total_updates))
        new, _ = jax.jit(algo.update)(
            st, make_batch(jax.random.PRNGKey(1)), jax.random.PRNGKey(2), hp
        )
        steps[frac] = jax.tree.map(lambda a, b: np.asarray(a) - np.asarray(b), new, st)
    full, part = steps[1.0].critic_params, steps[0.25].critic_params
    assert not allclose(full, jax.tree.map(np.zeros_like, full), atol=1e-7)
    assert allclose(part, jax.tree.map(lambda x: 0.25 * x, full), atol=1e-7)

    def size(tree):
        return sum(float(np.abs(x).sum()) for x in jax.tree.leaves(tree))

    # the actor's gradient is taken on the updated critic, so only its step size is comparable
    ratio = size(steps[0.25].actor_params) / size(steps[1.0].actor_params)
    assert ratio == pytest.approx(0.25, rel=0.02)
    if name == "masac":
        assert allclose(steps[0.25].log_alpha, steps[1.0].log_alpha, atol=1e-7)


def test_maac_counterfactual_baseline_marginalizes_own_action():
    """b_i averages Q_i over robot i's own sampled actions: it ignores robot i's stored action
    but not the others', and equals the mean of q_own over the same samples."""
    cfg = _cfg("maac", maac_action_samples=16)
    algo = make_algorithm(cfg)
    st = jax.jit(algo.init)(jax.random.PRNGKey(0), cfg.default_hparams())
    critics = make_critics(cfg, heads=1)
    _, _, baseline = make_maac_losses(algo.actors, critics, 16)
    batch = make_batch(jax.random.PRNGKey(1))
    key = jax.random.PRNGKey(5)

    @jax.jit
    def both(batch):
        b = baseline(st.critic_params, st.actor_params, batch, key)

        def one(k):
            a = algo.actors.sample(st.actor_params, batch.obs, k)[0]
            return critics.q_own(st.critic_params, batch.critic_input(), batch.action, a)[0]

        return b, jnp.mean(jax.vmap(one)(jax.random.split(key, 16)), 0)

    b, direct = both(batch)
    moved = batch.replace(action=batch.action.at[:, 0].set(-batch.action[:, 0]))
    b2, _ = both(moved)
    np.testing.assert_allclose(b[:, 0], b2[:, 0], atol=1e-6)
    assert not np.allclose(b[:, 1:], b2[:, 1:], atol=1e-6)
    np.testing.assert_allclose(b, direct, atol=1e-5)


@pytest.mark.parametrize("name", sorted(BASELINES))
def test_baseline_trains_deterministically_with_finite_metrics(name, tmp_path):
    """Same key, same result; another key, another; finite metrics; every update counted; and
    the trained state (networks, targets, optimizers, replay, worlds, keys) goes through the
    checkpointer bit for bit (the shared trainer's resume is tested in test_train_cli.py)."""
    from masac_jax.checkpoint import Checkpointer
    from masac_jax.config import config_to_dict

    cfg = _cfg(name)
    tr = make_train(cfg)
    hp = cfg.default_hparams()
    train = jax.jit(tr.train)
    s1, m1 = train(jax.random.PRNGKey(0), hp)
    s2, _ = train(jax.random.PRNGKey(0), hp)
    s3, _ = train(jax.random.PRNGKey(1), hp)
    for leaf in jax.tree.leaves(m1):
        assert np.all(np.isfinite(leaf))
    a = lambda s: tr.algorithm.actor_params(s.algo)
    assert allclose(a(s1), a(s2), atol=0)
    assert not allclose(a(s1), a(s3), atol=1e-6)
    assert int(tr.algorithm.updates(s1.algo)) == cfg.num_iters * cfg.updates_per_iter
    meta = {"config": config_to_dict(cfg), "num_seeds": 1}
    with Checkpointer(tmp_path / "ck") as ck:
        ck.save(1, s1, meta, {"eval_score": 0.0})
        step, back = ck.restore(jax.eval_shape(lambda: s1), meta)
    assert step == 1 and allclose(back, s1, atol=0)


TWO_ROBOTS = EvalCase("random", 2, 0.6, 30)
# World-steps per learner: the deterministic learners' noise schedule spans the budget, and they
# need about twice the soft learners' (measured: MADDPG 0.29 and 0.79 success on two seeds at 50k,
# MATD3 0.09 on both; 0.92 / 4 % and 1.00 / 23 % collision episodes at 100k, seed 0). Seed 0 of
# the soft learners, success / collision episodes after each 4k-step chunk: MASAC 0.35, 0.77,
# 0.92 / 0.5 % at 32k, 36k, 40k; MAAC 0.66, 0.85, 0.86 / 2.5 %.
LEARN_BUDGET = {"masac": 40_000, "maac": 40_000, "maddpg": 100_000, "matd3": 100_000}


@pytest.mark.slow
@pytest.mark.parametrize("name", ["masac", "maddpg", "matd3", "maac"])
def test_learner_learns_two_robot_task_with_interaction(name):
    """Two robots in a 1.2 m arena (they meet in most scenes), with the mild penalties below,
    learn to at least 50 % validation success within ``LEARN_BUDGET`` world-steps (4 updates per
    16 world-steps)."""
    env = PRESETS["cpu"].env.replace(
        collision_penalty=-2.0,
        margin_penalty=-0.2,
        margin_slope=1.0,
        observe_neighbor_gap=False,
        num_robots=2,
        min_team_size=0,
        density_min=0.0,
        density_max=0.0,
        arena_half_size=TWO_ROBOTS.arena_half_size,
        episode_length=TWO_ROBOTS.episode_length,
    )
    # the preset as `--algo NAME` gives it: the learner's own defaults (MAAC's attention critic,
    # Eq. (10)'s action range for every learner but MASAC)
    cfg = dataclasses.replace(
        learner_config(PRESETS["cpu"], name),
        env=env,
        actor_hidden=(64, 64),
        critic_hidden=(64, 64),
        batch_size=64,
        buffer_size=50_000,
        gamma=0.95,  # the discount LEARN_BUDGET was measured at (the preset's is 0.99)
        collision_terminal=False,  # as LEARN_BUDGET was measured (the preset's is True)
        collision_forfeit=0.0,  # needs collision_terminal
        actor_average=0.0,  # the check reads the latest actor, as LEARN_BUDGET was measured
        total_env_steps=LEARN_BUDGET[name],
        warmup_env_steps=2_000,
        iters_per_chunk=250,
    )
    tr = make_train(cfg)
    hp = cfg.default_hparams()

    @jax.jit(compiler_options=OPTIMIZED)
    def success(ts):
        actor = tr.algorithm.actor_params(ts.algo)
        ctrl = lambda k, obs, s: tr.algorithm.actors.deterministic(actor, obs)
        return evaluate_case(ctrl, TWO_ROBOTS, cfg.env, 200, split="val")

    ts = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
    ts = jax.jit(tr.warmup, compiler_options=OPTIMIZED)(ts, hp)
    before = success(ts)
    chunk = jax.jit(tr.chunk, compiler_options=OPTIMIZED)
    for _ in range(cfg.num_chunks):
        ts, _ = chunk(ts, hp)
    after = success(ts)
    assert float(before["success"]) < 0.1
    assert float(after["success"]) >= 0.5, after
    assert float(after["collision_episode"]) <= 0.3, after
