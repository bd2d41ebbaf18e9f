"""Policies: save/load for stochastic and deterministic actors, clear errors on bad files, the
observation and dynamics fields a policy fixes, and loading from a training run."""

from __future__ import annotations

import dataclasses
import json

import jax
import numpy as np
import pytest
from configs import TINY

from masac_jax.algos import make_algorithm
from masac_jax.policy import DYNAMICS_FIELDS, OBS_FIELDS, Policy, load_pretrained


def _policy(kind: str, action_range: float = 1.0, **changes) -> Policy:
    """A freshly initialized policy of ``TINY`` (with ``changes``) for the actor ``kind``."""
    cfg = dataclasses.replace(
        TINY,
        algorithm="masac" if kind == "gaussian" else "maddpg",
        action_range=action_range,
        **changes,
    )
    algo = make_algorithm(cfg)
    st = jax.jit(algo.init)(jax.random.PRNGKey(0), cfg.default_hparams())
    return Policy.from_config(algo.actor_params(st), cfg, algo.actors.kind, {"note": "test"})


@pytest.mark.parametrize("kind", ["gaussian", "deterministic"])
def test_save_load_roundtrip_keeps_actions(kind, tmp_path):
    pol = _policy(kind)
    obs = jax.random.normal(jax.random.PRNGKey(1), (5, 4, pol.obs_dim))
    pol.save(tmp_path)
    back = Policy.load(tmp_path)
    assert back.kind == kind and back.info == {"note": "test"}
    assert back.env_fields == pol.env_fields
    np.testing.assert_array_equal(jax.jit(back.act)(obs), jax.jit(pol.act)(obs))
    a = np.asarray(jax.jit(pol.act)(obs))
    assert a.shape == (5, 4, 2) and np.abs(a).max() <= 1.0
    if kind == "gaussian":
        s1 = jax.jit(pol.act)(obs, jax.random.PRNGKey(2))
        assert not np.allclose(s1, a) and np.abs(np.asarray(s1)).max() <= 1.0
    else:
        with pytest.raises(ValueError, match="deterministic policy has no sampled actions"):
            pol.act(obs, jax.random.PRNGKey(2))


def test_a_policy_that_observes_the_steps_left_keeps_them_and_older_files_do_not(tmp_path):
    """A policy trained with ``observe_time_left`` reads one more column, saves the switch and its
    horizon, and refuses a world without them; a policy.json written before the fields existed
    loads as not observing the time."""
    env = dataclasses.replace(TINY.env, observe_time_left=True, time_left_horizon=30)
    timed = _policy("gaussian", env=env, time_limit_terminal=True)
    assert timed.obs_dim == _policy("gaussian").obs_dim + 1
    timed.save(tmp_path)
    back = Policy.load(tmp_path)
    p = back.env_params(3, episode_length=50)
    assert p.observe_time_left and p.time_left_horizon == 30 and p.episode_length == 50
    with pytest.raises(ValueError, match="trained with observe_time_left=True"):
        back.env_params(3, observe_time_left=False)
    old = _policy("gaussian")
    old.save(tmp_path / "old")
    meta = json.loads((tmp_path / "old" / "policy.json").read_text())
    assert meta["env_fields"].pop("observe_time_left") is False
    del meta["env_fields"]["time_left_horizon"]
    (tmp_path / "old" / "policy.json").write_text(json.dumps(meta))
    assert not Policy.load(tmp_path / "old").env_params(3).observe_time_left


def test_widened_action_range_saturates_at_a_finite_mean_and_survives_save_load(tmp_path):
    narrow, wide = _policy("gaussian"), _policy("gaussian", action_range=1.25)
    obs = 3.0 * jax.random.normal(jax.random.PRNGKey(1), (64, 4, wide.obs_dim))
    a1, a2 = np.asarray(narrow.act(obs)), np.asarray(wide.act(obs))
    np.testing.assert_allclose(a2, np.clip(1.25 * a1, -1.0, 1.0), atol=1e-6)
    assert np.abs(a1).max() < 1.0 and (np.abs(a2) == 1.0).any()
    key = jax.random.PRNGKey(2)
    (s1, lp1), (s2, lp2) = (p.actors.sample(p.actor_params, obs, key) for p in (narrow, wide))
    np.testing.assert_allclose(s2, np.clip(1.25 * s1, -1.0, 1.0), atol=1e-6)
    np.testing.assert_allclose(lp1 - lp2, 2 * np.log(1.25), rtol=1e-4)
    wide.save(tmp_path)
    back = Policy.load(tmp_path)
    assert back.actors.action_range == 1.25
    np.testing.assert_array_equal(back.act(obs), wide.act(obs))
    meta = json.loads((tmp_path / "policy.json").read_text())
    del meta["action_range"]  # a policy saved before the field existed acts as Eq. (10)
    (tmp_path / "policy.json").write_text(json.dumps(meta))
    assert Policy.load(tmp_path).actors.action_range == 1.0
    meta["action_range"] = 0.5
    (tmp_path / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="action_range must be a finite number >= 1"):
        Policy.load(tmp_path)


def test_policy_fixes_observation_and_dynamics_fields():
    pol = _policy("gaussian")
    assert set(pol.env_fields) == set(OBS_FIELDS) | set(DYNAMICS_FIELDS)
    p = pol.env_params(7, arena_half_size=1.5, episode_length=90)
    assert (p.num_robots, p.arena_half_size, p.episode_length) == (7, 1.5, 90)
    for name, value in (("damping", 0.5), ("dt", 0.05), ("sensing_radius", 3.0)):
        with pytest.raises(ValueError, match=f"trained with {name}="):
            pol.env_params(3, **{name: value})
        with pytest.raises(ValueError, match=f"EnvParams.{name}="):
            pol.check_params(p.replace(**{name: value}))
    pol.check_params(p)  # the policy's own world passes


def test_corrupt_or_truncated_files_name_the_file(tmp_path):
    pol = _policy("gaussian")
    pol.save(tmp_path)
    (tmp_path / "policy.json").write_text('{"actor_hidden": [16]')  # truncated json
    with pytest.raises(ValueError, match="policy.json is not a valid policy file"):
        Policy.load(tmp_path)
    pol.save(tmp_path)
    raw = (tmp_path / "actor_params.npz").read_bytes()
    (tmp_path / "actor_params.npz").write_bytes(raw[: len(raw) // 2])
    with pytest.raises(ValueError, match="actor_params.npz is corrupt or truncated"):
        Policy.load(tmp_path)
    (tmp_path / "actor_params.npz").unlink()
    with pytest.raises(FileNotFoundError, match="no actor_params.npz"):
        Policy.load(tmp_path)
    pol.save(tmp_path)
    meta = json.loads((tmp_path / "policy.json").read_text())
    meta["obs_dim"] += 1
    (tmp_path / "policy.json").write_text(json.dumps(meta))
    with pytest.raises(ValueError, match="obs_dim"):
        Policy.load(tmp_path)


def test_obs_shape_checked_and_unknown_pretrained_name():
    pol = _policy("gaussian")
    with pytest.raises(ValueError, match=f"obs_dim={pol.obs_dim}"):
        pol.act(np.zeros((3, pol.obs_dim + 1)))
    with pytest.raises(ValueError, match="unknown learner 'qmix'"):
        load_pretrained("qmix")
    shipped = load_pretrained()
    a = np.asarray(jax.jit(shipped.act)(np.zeros((3, shipped.obs_dim))))
    assert a.shape == (3, 2) and np.isfinite(a).all()


def test_learners_without_a_shipped_policy_say_how_to_make_one(monkeypatch, tmp_path):
    import masac_jax.policy as policy_mod
    from masac_jax.frontends import load_frontend

    monkeypatch.setattr(policy_mod, "PRETRAINED_DIR", tmp_path)
    with pytest.raises(FileNotFoundError, match="experiments.train --algo matd3"):
        load_pretrained("matd3")
    with pytest.raises(FileNotFoundError, match="experiments.export_policy runs/maac"):
        load_frontend("maac")
    shipped = _policy("deterministic")
    shipped.info = {"algorithm": "maddpg"}
    shipped.save(tmp_path / "maddpg")
    pol, label = load_frontend("maddpg")
    assert label == "MADDPG (shipped policy)" and pol.kind == "deterministic"
    assert load_frontend(tmp_path / "maddpg")[1] == "MADDPG (maddpg)"


def test_average_policies_is_the_mean_of_the_actor_parameters_and_refuses_other_architectures():
    from policies import random_policy

    from masac_jax.policy import average_policies

    a, b = random_policy(seed=0, hidden=(8,)), random_policy(seed=1, hidden=(8,))
    a.info = {"seed": 0}
    avg = average_policies([a, b])
    for x, y, m in zip(*(jax.tree.leaves(p.actor_params) for p in (a, b, avg)), strict=True):
        np.testing.assert_allclose(m, (np.asarray(x) + np.asarray(y)) / 2, rtol=1e-6)
    obs = jax.random.normal(jax.random.PRNGKey(2), (3, a.obs_dim))
    assert not np.allclose(avg.act(obs), a.act(obs)) and not np.allclose(avg.act(obs), b.act(obs))
    assert avg.info == {"seed": 0, "averaged": 2} and a.info == {"seed": 0}
    with pytest.raises(ValueError, match=r"policies\[1\] differs from policies\[0\]"):
        average_policies([a, random_policy(seed=1, hidden=(16,))])
    with pytest.raises(ValueError, match="policies must hold at least one Policy"):
        average_policies([])
