"""MASAC learner, critics and trainer: losses, masks, shapes, determinism, compile count, vmap."""

from __future__ import annotations

import dataclasses
import math

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configs import (
    LOCAL,
    MIXED,
    TINY,
    allclose,
    init_algo,
    make_batch,
    make_piled_batch,
    write_run,
)

from envs import EnvParams, MultiRobotEnv, obs_layout
from masac_jax.algos import ALGORITHMS, learner_config, make_algorithm
from masac_jax.algos.masac import make_losses
from masac_jax.buffer import buffer_add, buffer_init, buffer_sample
from masac_jax.config import PRESETS, config_from_dict, config_to_dict
from masac_jax.evaluate import evaluate_case
from masac_jax.networks import CriticInput
from masac_jax.train import make_train


def _critics(config):
    from masac_jax.algos.common import make_critics

    return make_critics(config, heads=2)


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
    # the paper's reward and its Eq. (11) reading of the observation
    e = p.env
    assert (e.goal_reward, e.collision_penalty, e.margin_penalty, e.margin_slope) == (
        1.0,
        -0.35,
        -0.35,
        0.05,
    )
    assert (e.obs_mode, e.index_slots, e.num_neighbors, e.sensing_radius) == (
        "paper",
        3,
        2,
        float("inf"),
    )
    assert p.critic == "per_robot" and not p.share_actor_params


def test_default_preset_is_mixed_team_and_local():
    p = PRESETS["cpu"]
    lo, hi = p.env.team_range
    assert lo < hi and p.env.density_max > 0
    assert p.critic in LOCAL and p.share_actor_params
    assert np.isfinite(p.env.sensing_radius)


def test_default_preset_is_the_shipped_runs_config():
    """The docs' claim: the shipped policy's run is the `cpu` preset, field for field, and the
    shipped checkpoint is one of its chunks."""
    import json
    from pathlib import Path

    from masac_jax.policy import load_pretrained

    info = load_pretrained().info
    training = Path(__file__).resolve().parents[1] / "docs" / "results" / "training"
    saved = json.loads((training / f"{Path(info['run_dir']).name}_config.json").read_text())
    run = config_from_dict(saved["config"])
    preset = PRESETS["cpu"]
    assert run == preset
    assert 0 < info["chunk"] <= preset.num_chunks


def test_config_roundtrip_and_validation():
    for cfg in PRESETS.values():
        assert config_from_dict(config_to_dict(cfg)) == cfg
    bad = {
        "batch_size": 0,
        "tau": 1.5,
        "gamma": 1.0,
        "critic": "joint",
        "actor_hidden": (),
        "alpha_init": 0.0,
        "algorithm": "ppo",
        "eval_cases": ("random7",),
        "critic_neighbors": 0,
        "action_range": 0.9,
    }
    for name, value in bad.items():
        with pytest.raises(ValueError, match=name):
            make_train(dataclasses.replace(TINY, **{name: value}))
    with pytest.raises(ValueError, match="num_robots"):
        make_train(dataclasses.replace(TINY, env=EnvParams(num_robots=0)))
    # a global critic cannot serve a team-size range
    with pytest.raises(ValueError, match="critic='per_robot'.*team-size range"):
        make_train(dataclasses.replace(MIXED, critic="per_robot"))
    with pytest.raises(ValueError, match="time_limit_terminal=True needs env.observe_time_left"):
        make_train(dataclasses.replace(TINY, time_limit_terminal=True))
    with pytest.raises(ValueError, match="collision_value=-100.0 needs collision_terminal=True"):
        make_train(dataclasses.replace(TINY, collision_value=-100.0))
    with pytest.raises(ValueError, match="collision_forfeit=1.0 needs collision_terminal=True"):
        make_train(dataclasses.replace(TINY, collision_forfeit=1.0))
    with pytest.raises(ValueError, match="collision_forfeit must be >= 0"):
        make_train(dataclasses.replace(TINY, collision_terminal=True, collision_forfeit=-1.0))
    with pytest.raises(ValueError, match="collision_value_env_steps must be an int >= 0"):
        make_train(dataclasses.replace(TINY, collision_value_env_steps=-1))
    with pytest.raises(ValueError, match="collision_value must be finite"):
        make_train(dataclasses.replace(TINY, collision_terminal=True, collision_value=-math.inf))
    with pytest.raises(ValueError, match="action_range must be 1 for algorithm='maddpg'"):
        make_train(dataclasses.replace(TINY, algorithm="maddpg", action_range=1.25))
    # `--algo NAME` on the default preset (action_range 1.25) gives the other learners Eq. (10)
    assert PRESETS["cpu"].action_range == 1.25
    for name in ("maddpg", "matd3", "maac"):
        cfg = learner_config(PRESETS["cpu"], name)
        cfg.validate()
        assert cfg.action_range == 1.0
    with pytest.raises(ValueError, match="unknown algorithm 'ppo'.*masac"):
        make_algorithm(dataclasses.replace(TINY, algorithm="ppo"))
    assert set(ALGORITHMS) >= {"masac"}


def test_buffer_ring_wraps_and_samples_only_filled_rows():
    example = jax.tree.map(lambda x: x[0], make_batch(jax.random.PRNGKey(0), b=2))
    buf = buffer_init(example, 6)
    fill = lambda i: jax.tree.map(lambda x: jnp.full((2,) + x.shape, i, x.dtype), example)
    buf = buffer_add(buf, fill(1))  # partly filled: 2 of 6 rows
    s = buffer_sample(buf, jax.random.PRNGKey(0), 256)
    assert int(buf.size) == 2 and set(np.unique(s.reward).tolist()) == {1.0}
    for i in (2, 3, 4):  # 4 writes of 2 rows -> wraps once
        buf = buffer_add(buf, fill(i))
    assert int(buf.size) == 6 and int(buf.ptr) == 2
    assert buf.data.reward[:, 0].tolist() == [4, 4, 2, 2, 3, 3]
    s = buffer_sample(buf, jax.random.PRNGKey(0), 256)
    assert set(np.unique(s.reward).tolist()) == {2.0, 3.0, 4.0}


def _uses_next_value(critic: str, batch, collision_terminal: bool = False) -> bool:
    """Whether MASAC's critic loss on ``batch`` changes when the target critics change."""
    cfg = dataclasses.replace(TINY, critic=critic)
    algo, st = init_algo(cfg)
    critic_loss, _, _ = make_losses(algo.actors, _critics(cfg), -2.0, collision_terminal)
    other_target = jax.tree.map(lambda x: x + 0.5, st.target_critic_params)
    hp = cfg.default_hparams()

    def loss(target):
        return critic_loss(
            st.critic_params, target, st.actor_params, st.log_alpha, batch,
            jax.random.PRNGKey(2), hp,
        )[0]  # fmt: skip

    return not bool(jnp.allclose(loss(st.target_critic_params), loss(other_target)))


@pytest.mark.parametrize("critic", LOCAL + ("per_robot", "team"))
def test_critic_target_bootstraps_truncation_not_termination(critic):
    batch = make_batch(jax.random.PRNGKey(1))
    ended = lambda terminated: batch.replace(terminated=jnp.full_like(batch.terminated, terminated))
    # A true terminal ignores the next state's value; a truncation (terminated False) uses it.
    assert not _uses_next_value(critic, ended(True))
    assert _uses_next_value(critic, ended(False))


def _two_worlds_one_collision():
    """``(batch, hp)``: 2 worlds of 5 slots; in world 1 active robots 0 and 1 collide and
    inactive slot 3 lies on robot 2; world 0 has every pair apart."""
    hp = MIXED.default_hparams()
    batch = make_batch(jax.random.PRNGKey(1), MIXED, b=2)
    n = batch.active.shape[1]
    assert n == 5
    sd = float(hp.env.safe_distance)
    far = jnp.stack([jnp.arange(n) * 2.0 * sd, jnp.zeros(n)], -1)  # every pair apart
    near = far.at[1].set(far[0] + jnp.array([0.9 * sd, 0.0]))  # robots 0 and 1 collide
    near = near.at[3].set(far[2] + jnp.array([0.0, 0.5 * sd]))  # 3 on top of 2, inactive
    active = jnp.ones((2, n), bool).at[:, 3].set(False)
    b = batch.replace(
        next_pos=jnp.stack([far, near]), active=active, terminated=jnp.array([False, False])
    )
    return b, hp


def test_bootstrap_mask_stops_only_colliding_active_robots_when_switched_on():
    from masac_jax.algos.common import bootstrap_mask

    b, hp = _two_worlds_one_collision()
    n = b.active.shape[1]
    want = np.ones((2, n), np.float32)
    want[1, :2] = 0.0  # only the active colliding pair stops; robot 2 is hit by no active robot
    np.testing.assert_array_equal(bootstrap_mask(b, hp, True), want)
    np.testing.assert_array_equal(bootstrap_mask(b, hp, False), np.ones((2, n)))
    term = b.replace(terminated=jnp.array([True, False]))
    np.testing.assert_array_equal(bootstrap_mask(term, hp, False)[0], np.zeros(n))


def test_bootstrapped_value_adds_the_fixed_value_and_the_forfeit_on_colliding_robots_only():
    from masac_jax.algos.common import bootstrapped_value

    b, hp = _two_worlds_one_collision()
    n = b.active.shape[1]
    hp = hp.replace(
        reward_scale=jnp.float32(2.0),
        collision_value=jnp.float32(-10.0),
        collision_forfeit=jnp.float32(2.0),
    )
    v = jnp.full((2, n), 3.0).at[1, 1].set(-4.0)  # robot 1's next value is negative
    want = np.asarray(v).copy()
    want[1, 0] = -10.0 * 2.0 - 2.0 * 3.0  # no bootstrap, the fixed value, twice the value lost
    want[1, 1] = -10.0 * 2.0  # a negative next value is not forfeited
    np.testing.assert_allclose(bootstrapped_value(b, hp, True, v), want)
    np.testing.assert_allclose(bootstrapped_value(b, hp, False, v), v)
    plain = hp.replace(collision_value=jnp.float32(0.0), collision_forfeit=jnp.float32(0.0))
    np.testing.assert_allclose(bootstrapped_value(b, plain, True, v), np.where(want != v, 0, v))
    # the team: world 1 stops bootstrapping, takes the fixed value per robot and one forfeit
    team = bootstrapped_value(b, hp, True, jnp.full((2, 1), 3.0), team=True)
    np.testing.assert_allclose(team, [[3.0], [2 * -10.0 * 2.0 - 2.0 * 3.0]])


@pytest.mark.parametrize("critic", ("knn", "team"))
def test_collision_value_enters_the_target_as_gamma_times_the_value(critic):
    """With every robot colliding, a collision value v gives the loss that value 0 gives on
    rewards raised by gamma * v: the target is ``r + gamma * v``, for the per-robot and the team
    critic alike."""
    cfg = dataclasses.replace(TINY, critic=critic)
    algo, st = init_algo(cfg)
    hp = cfg.default_hparams()
    piled = make_piled_batch(jax.random.PRNGKey(1))

    critic_loss, _, _ = make_losses(algo.actors, _critics(cfg), -2.0, True)

    def loss(value, b):
        return critic_loss(
            st.critic_params, st.target_critic_params, st.actor_params, st.log_alpha, b,
            jax.random.PRNGKey(2), hp.replace(collision_value=jnp.float32(value)),
        )[0]  # fmt: skip

    shifted = piled.replace(reward=piled.reward + hp.gamma * -100.0)
    np.testing.assert_allclose(loss(-100.0, piled), loss(0.0, shifted), rtol=1e-5)
    assert not np.isclose(loss(-100.0, piled), loss(0.0, piled))


@pytest.mark.parametrize("critic", ("knn", "team"))
def test_collision_terminal_target_ignores_the_next_value_after_a_collision(critic):
    # Every robot of every world collides: all active robots in one point.
    piled = make_piled_batch(jax.random.PRNGKey(1))
    assert piled.active.shape[1] >= 2
    assert not _uses_next_value(critic, piled, collision_terminal=True)
    assert _uses_next_value(critic, piled, collision_terminal=False)


@pytest.mark.parametrize("critic", LOCAL + ("per_robot",))
def test_actor_loss_replaces_only_own_action(critic):
    """Robot i's term of the actor loss must not depend on its own stored action (Eq. (9)
    replaces it with the fresh one), but does depend on the others' stored actions."""
    cfg = dataclasses.replace(TINY, critic=critic)
    algo, st = init_algo(cfg)
    critics = _critics(cfg)
    batch = make_batch(jax.random.PRNGKey(1))
    fresh = jax.random.uniform(jax.random.PRNGKey(3), batch.action.shape, minval=-1, maxval=1)
    inp = batch.critic_input()

    def q_own(stored):
        return jax.jit(critics.q_own)(st.critic_params, inp, stored, fresh)  # [2, B, N]

    moved = batch.action.at[:, 0].set(-batch.action[:, 0])
    q0, q1 = q_own(batch.action), q_own(moved)
    np.testing.assert_allclose(q0[..., 0], q1[..., 0], atol=1e-6)
    assert not np.allclose(q0[..., 1:], q1[..., 1:], atol=1e-6)
    # and q_own with fresh == stored is the plain Q of the joint action
    np.testing.assert_allclose(
        jax.jit(critics.q_own)(st.critic_params, inp, batch.action, batch.action),
        jax.jit(critics.q)(st.critic_params, inp, batch.action),
        atol=1e-5,
    )


@pytest.mark.parametrize("critic", LOCAL)
def test_masked_slot_never_changes_actor_or_critic_output(critic):
    """Whatever an inactive slot holds (state, observation, action), the active robots' actions
    and Q values are unchanged."""
    cfg = dataclasses.replace(MIXED, critic=critic)
    algo, st = init_algo(cfg)
    critics = _critics(cfg)
    b = make_batch(jax.random.PRNGKey(4), cfg, b=16)
    act = b.active.at[:, -2:].set(False).at[:, :2].set(True)  # slots 3, 4 inactive everywhere
    b = b.replace(active=act)
    inp = b.critic_input()
    noise = lambda k, x: x + jax.random.normal(k, x.shape) * 3.0
    ks = jax.random.split(jax.random.PRNGKey(5), 4)
    m = ~act[..., None]
    garbage = CriticInput(
        obs=jnp.where(m, noise(ks[0], inp.obs), inp.obs),
        pos=jnp.where(m, noise(ks[1], inp.pos), inp.pos),
        vel=jnp.where(m, noise(ks[2], inp.vel), inp.vel),
        goal=inp.goal,
        active=act,
    )
    action2 = jnp.where(m, noise(ks[3], b.action), b.action)
    q = jax.jit(critics.q)(st.critic_params, inp, b.action)
    q2 = jax.jit(critics.q)(st.critic_params, garbage, action2)
    keep = np.broadcast_to(np.asarray(act), q.shape)
    np.testing.assert_allclose(np.asarray(q)[keep], np.asarray(q2)[keep], atol=1e-5)
    a1 = jax.jit(algo.actors.deterministic)(st.actor_params, inp.obs)
    a2 = jax.jit(algo.actors.deterministic)(st.actor_params, garbage.obs)
    np.testing.assert_allclose(a1[act], a2[act], atol=1e-6)


@pytest.mark.parametrize("critic", LOCAL)
def test_local_critic_follows_a_swap_of_two_robots(critic):
    """Swapping the slots of two robots swaps their Q values (a transposition, not a cyclic
    relabelling)."""
    cfg = dataclasses.replace(TINY, critic=critic)
    _, st = init_algo(cfg)
    critics = _critics(cfg)
    b = make_batch(jax.random.PRNGKey(1))
    perm = jnp.array([1, 0, 2])
    sw = lambda x: x[:, perm]
    inp = b.critic_input()
    inp_p = CriticInput(*(sw(x) for x in inp))
    q = jax.jit(critics.q)(st.critic_params, inp, b.action)
    qp = jax.jit(critics.q)(st.critic_params, inp_p, sw(b.action))
    np.testing.assert_allclose(qp, q[..., perm], atol=1e-5)
    assert not np.allclose(q[..., 0], q[..., 1], atol=1e-4)  # the two robots do differ


def test_attention_weights_sum_to_one_over_active_others():
    cfg = dataclasses.replace(MIXED, critic="attention")
    _, st = init_algo(cfg)
    critics = _critics(cfg)
    b = make_batch(jax.random.PRNGKey(6), cfg, b=16)
    w = jax.jit(critics.attention_weights)(st.critic_params, b.critic_input(), b.action)
    w = np.asarray(w)  # [2, B, H, N, N]
    act = np.asarray(b.active)
    others = act[:, None, :, None] & act[:, None, None, :] & ~np.eye(act.shape[1], dtype=bool)
    assert np.all(w[:, ~np.broadcast_to(others, w.shape[1:])] == 0)
    rows = w.sum(-1)  # [2, B, H, N]
    has = (act.sum(-1)[:, None, None] > 1) & act[:, None, :]
    np.testing.assert_allclose(rows[:, np.broadcast_to(has, rows.shape[1:])], 1.0, atol=1e-5)


def test_temperature_moves_towards_target_entropy():
    """Eq. (14): entropy above the target lowers alpha, below it raises alpha."""
    cfg = TINY
    algo, st = init_algo(cfg)
    _, _, alpha_loss = make_losses(algo.actors, _critics(cfg), -2.0)
    active = jnp.ones((8, 3), bool)
    grad = jax.jit(lambda logp: jax.grad(lambda la: alpha_loss(la, logp, active)[0])(st.log_alpha))
    # log pi = 0 -> entropy 0 > -2: gradient on log alpha positive, so descent lowers alpha
    assert np.all(np.asarray(grad(jnp.zeros((8, 3)))) > 0)
    assert np.all(np.asarray(grad(jnp.full((8, 3), 5.0))) < 0)  # entropy -5 < -2: raise alpha
    # a slot that is never active gets no gradient
    g = jax.grad(lambda la: alpha_loss(la, jnp.zeros((8, 3)), active.at[:, 2].set(False))[0])(
        st.log_alpha
    )
    assert float(g[2]) == 0.0


def test_update_polyak_averages_targets_and_delays_the_actor():
    cfg = dataclasses.replace(TINY, tau=0.25, actor_delay=3)
    algo, st = init_algo(cfg)
    batch = make_batch(jax.random.PRNGKey(1))
    hp = cfg.default_hparams()
    upd = jax.jit(algo.update)
    actor_changes = 0
    for i in range(6):
        new, _ = upd(st, batch, jax.random.PRNGKey(10 + i), hp)
        want = jax.tree.map(
            lambda c, t: 0.25 * c + 0.75 * t, new.critic_params, st.target_critic_params
        )
        assert allclose(new.target_critic_params, want, atol=1e-6)
        actor_changes += not allclose(new.actor_params, st.actor_params, atol=0)
        st = new
    assert actor_changes == 2 and int(st.updates) == 6  # updates 0 and 3 of 6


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
    assert allclose(s1.algo.actor_params, s2.algo.actor_params, atol=0)
    differ = jax.tree.map(
        lambda a, b: np.array_equal(a, b), s1.algo.actor_params, s3.algo.actor_params
    )
    assert not any(jax.tree.leaves(differ))
    assert not np.array_equal(s1.buffer.data.obs, s3.buffer.data.obs)


def _warmed_up(env: EnvParams, **changes):
    """``(config, state, replay rows as numpy, rows filled)`` after ``TINY``'s 4 worlds took 12
    random warm-up steps in ``env``."""
    cfg = dataclasses.replace(
        TINY, env=env, warmup_env_steps=4 * 12, total_env_steps=4 * 12, **changes
    )
    tr = make_train(cfg)
    hp = cfg.default_hparams()
    ts = jax.jit(tr.warmup)(jax.jit(tr.init)(jax.random.PRNGKey(0), hp), hp)
    return cfg, ts, jax.tree.map(np.asarray, ts.buffer.data), int(ts.buffer.size)


def test_trainer_stores_terminated_and_pre_reset_next_state():
    """Replay keeps ``terminated`` (never the time-limit truncation) and the last state of a
    finished episode, not the auto-reset one."""
    cfg, ts, d, rows = _warmed_up(EnvParams(episode_length=5))
    assert rows == 48 and not d.terminated[:rows].any()  # 2 truncations per world, no terminal
    # rows are written 4 (worlds) at a time; step 5 ends each episode (row block 4)
    end = slice(16, 20)
    nxt = slice(20, 24)  # the first step of the next episode
    step = np.linalg.norm(d.next_pos[end] - d.pos[end], axis=-1)
    assert step.max() < 0.2  # one step of motion, not a jump to a fresh scene
    assert not np.allclose(d.pos[nxt], d.next_pos[end])  # the reset scene starts elsewhere
    env = MultiRobotEnv()
    for w in range(4):
        st = jax.tree.map(lambda x, w=w: x[w], ts.env_state).replace(
            pos=jnp.asarray(d.next_pos[end][w]),
            vel=jnp.asarray(d.next_vel[end][w]),
            goal=jnp.asarray(d.goal[end][w]),
        )
        np.testing.assert_allclose(env.get_obs(st, cfg.env), d.next_obs[end][w], atol=1e-6)


def test_time_limit_terminal_stores_the_truncations_as_terminals():
    """With the steps left observed and ``time_limit_terminal``, the replay marks exactly the
    time-limit steps terminal (every world's steps 5 and 10), so their targets do not bootstrap;
    the next observation there reads 0 steps left."""
    env = EnvParams(episode_length=5, observe_time_left=True, time_left_horizon=4)
    _, _, d, rows = _warmed_up(env, time_limit_terminal=True)
    steps = np.arange(rows) // 4 + 1  # rows are written 4 (worlds) at a time
    np.testing.assert_array_equal(d.terminated[:rows], steps % 5 == 0)
    col = obs_layout(env)["time_left"]
    left = d.next_obs[:rows, :, col][..., 0]
    t_after = (steps - 1) % 5 + 1  # the episode's time after the row's step
    want = np.broadcast_to(np.minimum(5 - t_after, 4)[:, None] / 4, left.shape)
    np.testing.assert_allclose(left, want, atol=1e-6)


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
    first = jax.tree.map(lambda x: x[0], states.algo.actor_params)
    assert allclose(first, single.algo.actor_params, atol=1e-5)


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


def test_actor_average_is_the_polyak_average_that_evaluations_and_checkpoints_read(tmp_path):
    """With ``actor_average``, each iteration moves the average towards the learner's actor at
    that rate; ``evaluate`` and ``load_policy`` read the average. Without it the state holds no
    average, the policy is the learner's latest actor, and a run written before the field
    existed loads."""
    from masac_jax.algos.common import polyak
    from masac_jax.policy import load_policy

    cfg = dataclasses.replace(TINY, actor_average=0.25, iters_per_chunk=1)
    tr, hp = make_train(cfg), cfg.default_hparams()
    actor = lambda ts: tr.algorithm.actor_params(ts.algo)
    ts0 = jax.jit(tr.warmup)(jax.jit(tr.init)(jax.random.PRNGKey(0), hp), hp)
    assert allclose(ts0.actor_avg, actor(ts0), atol=0)
    chunk = jax.jit(tr.chunk)
    ts1, _ = chunk(ts0, hp)
    ts2, _ = chunk(ts1, hp)
    for before, after in ((ts0, ts1), (ts1, ts2)):
        expected = polyak(actor(after), before.actor_avg, 0.25)
        assert allclose(after.actor_avg, expected, atol=1e-7)
    assert not allclose(ts2.actor_avg, actor(ts2), atol=1e-6)
    assert tr.policy_params(ts2) is ts2.actor_avg
    det = lambda k, obs, s: tr.algorithm.actors.deterministic(ts2.actor_avg, obs)
    want = evaluate_case(det, "random3", cfg.env, cfg.eval_episodes, split="val")
    got = jax.jit(tr.evaluate)(ts2)
    assert float(got["random3/min_distance"]) == pytest.approx(float(want["min_distance"]))
    meta = {"config": config_to_dict(cfg), "num_seeds": 1}
    run = write_run(tmp_path / "run", jax.tree.map(lambda x: x[None], ts2), meta)
    assert allclose(load_policy(run).actor_params, ts2.actor_avg, atol=0)
    off = make_train(TINY)
    ts = jax.jit(off.init)(jax.random.PRNGKey(0), TINY.default_hparams())
    assert not hasattr(ts, "actor_avg") and off.policy_params(ts) is ts.algo.actor_params
    # a run written before the field existed (its config.json and checkpoint lack it) still loads
    meta = {"config": config_to_dict(TINY), "num_seeds": 1}
    del meta["config"]["actor_average"]
    old = write_run(tmp_path / "old", jax.tree.map(lambda x: x[None], ts), meta)
    assert allclose(load_policy(old).actor_params, ts.algo.actor_params, atol=0)
    with pytest.raises(ValueError, match=r"TrainConfig.actor_average must be in \[0, 1\)"):
        dataclasses.replace(TINY, actor_average=1.0).validate()


def test_evaluate_uses_validation_scenes_and_deterministic_actions(tiny_run):
    tr, hp, _ = tiny_run
    ts = jax.jit(tr.init)(jax.random.PRNGKey(0), hp)
    ev = jax.jit(tr.evaluate)(ts)
    actor = ts.algo.actor_params
    det = lambda k, obs, s: tr.algorithm.actors.deterministic(actor, obs)
    sampled = lambda k, obs, s: tr.algorithm.actors.sample(actor, obs, k)[0]
    m_det = evaluate_case(det, "random3", TINY.env, TINY.eval_episodes, split="val")
    m_test = evaluate_case(det, "random3", TINY.env, TINY.eval_episodes, split="test")
    m_smp = evaluate_case(sampled, "random3", TINY.env, TINY.eval_episodes, split="val")
    for k in ("success", "total_distance", "total_time", "collisions", "min_distance"):
        np.testing.assert_allclose(ev[f"random3/{k}"], m_det[k], rtol=1e-6)
        np.testing.assert_allclose(ev[k], m_det[k], rtol=1e-6)  # one case: mean = the case
    assert float(ev["total_distance"]) != float(m_smp["total_distance"])
    assert float(ev["total_distance"]) != float(m_test["total_distance"])  # other scenes
    np.testing.assert_allclose(ev["score"], ev["success"] - ev["collision_episode"])


def test_tiny_mixed_team_training_run():
    """Padded slots, team sizes 2..5 and density arenas train end to end in one program; the
    replay holds every team size; validation covers two team sizes."""
    tr = make_train(MIXED)
    hp = MIXED.default_hparams()
    ts, m = jax.jit(tr.train)(jax.random.PRNGKey(0), hp)
    assert m["alpha"].shape == (MIXED.num_chunks, 5)
    for leaf in jax.tree.leaves(m):
        assert np.all(np.isfinite(leaf))
    sizes = np.asarray(ts.buffer.data.active[: int(ts.buffer.size)]).sum(-1)
    assert set(np.unique(sizes).tolist()) == {2, 3, 4, 5}
    ev = jax.jit(tr.evaluate)(ts)
    assert {"random3/success", "random6/success", "score"} <= set(ev)


def test_penalty_curriculum_moves_the_weights_linearly_then_holds():
    cfg = dataclasses.replace(
        TINY,
        curriculum_env_steps=100,
        final_collision_penalty=-5.0,
        final_margin_penalty=-0.6,
        final_margin_slope=3.0,
    )
    tr = make_train(cfg)
    hp = cfg.default_hparams()
    e0 = cfg.env
    weights = lambda p: (p.collision_penalty, p.margin_penalty, p.margin_slope)
    np.testing.assert_allclose(weights(tr.world(hp, jnp.int32(0))), weights(e0), rtol=1e-6)
    mid = [(a + b) / 2 for a, b in zip(weights(e0), (-5.0, -0.6, 3.0), strict=True)]
    np.testing.assert_allclose(weights(tr.world(hp, jnp.int32(50))), mid, rtol=1e-6)
    np.testing.assert_allclose(weights(tr.world(hp, jnp.int32(10**6))), (-5.0, -0.6, 3.0))
    assert make_train(TINY).world(hp, jnp.int32(50)) is hp.env  # no curriculum: the world as is


def test_collision_value_ramps_in_linearly_then_holds():
    cfg = dataclasses.replace(
        TINY, collision_terminal=True, collision_value=-100.0, collision_value_env_steps=200
    )
    tr = make_train(cfg)
    hp = cfg.default_hparams()
    value = lambda steps: float(tr.learner(hp, jnp.int32(steps)).collision_value)
    assert (value(0), value(50), value(200), value(10**6)) == (0.0, -25.0, -100.0, -100.0)
    assert (
        make_train(dataclasses.replace(cfg, collision_value_env_steps=0)).learner(hp, jnp.int32(0))
        is hp
    )  # no ramp: the full value from the start
