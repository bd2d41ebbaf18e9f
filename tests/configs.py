"""Shared small training configurations and helpers of the learner tests."""

from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from envs import EnvParams, MultiRobotEnv
from masac_jax.algos import make_algorithm
from masac_jax.buffer import Transition
from masac_jax.checkpoint import Checkpointer
from masac_jax.config import TrainConfig

# The tests run at XLA's CPU optimization level 0 (``conftest.py``); the few whose programs run
# long (learning checks, many re-solves) compile those at the default level with this.
OPTIMIZED = {"xla_backend_optimization_level": 3}

TINY = TrainConfig(
    num_envs=4,
    total_env_steps=4 * 40 + 64,
    warmup_env_steps=64,
    iters_per_chunk=20,
    buffer_size=512,
    batch_size=32,
    actor_hidden=(16,),
    critic_hidden=(16, 16),
    critic_embed=8,
    attention_heads=2,
    eval_episodes=4,
    eval_cases=("random3",),
)
# Padded: teams of 2..5 robots in 5 slots, arenas sized by density.
MIXED = dataclasses.replace(
    TINY,
    env=EnvParams(
        num_robots=5, min_team_size=2, density_min=0.75, density_max=1.5, episode_length=10
    ),
    eval_cases=("random3", "random6"),
)
LOCAL = ("knn", "deepsets", "attention")


def make_batch(key, config=TINY, b=8) -> Transition:
    """One transition per world of ``b`` fresh worlds stepped with random actions."""
    return _batch_jit(key, config.env, b)


def make_piled_batch(key, config=TINY, b=8) -> Transition:
    """``make_batch`` with every slot active and every robot ending its step on one point (so
    every robot collides), nothing terminated."""
    batch = make_batch(key, config, b)
    return batch.replace(
        next_pos=jnp.zeros_like(batch.next_pos),
        active=jnp.ones_like(batch.active),
        terminated=jnp.zeros_like(batch.terminated),
    )


def _transition(key, p: EnvParams, b: int) -> Transition:
    env = MultiRobotEnv()
    ks = jax.random.split(key, 3)
    obs, st = env.reset_batch(ks[0], p, b)
    a = jax.random.uniform(ks[1], (b, p.num_robots, 2), minval=-1, maxval=1)
    _, _, r, te, _, info = env.step_batch(ks[2], st, a, p)
    fin = info["final_state"]
    return Transition(
        obs=obs,
        action=a,
        reward=r,
        next_obs=info["final_obs"],
        terminated=te,
        pos=st.pos,
        vel=st.vel,
        next_pos=fin.pos,
        next_vel=fin.vel,
        goal=st.goal,
        active=st.active,
    )


_batch_jit = jax.jit(_transition, static_argnums=(2,))


def init_algo(config):
    algo = make_algorithm(config)
    return algo, jax.jit(algo.init)(jax.random.PRNGKey(0), config.default_hparams())


def write_run(out: Path, state, meta: dict, step: int = 1, score: float = 0.0) -> Path:
    """A run directory as experiments.train lays it out, without the training: ``state`` (a
    member axis first) as checkpoint ``step`` with validation score ``score``, and ``meta``
    (``{"config": ..., "num_seeds": ...}``) in the checkpoint and in ``config.json``."""
    with Checkpointer(out / "checkpoints") as ck:
        ck.save(step, state, meta, {"eval_score": score})
    (out / "config.json").write_text(json.dumps(meta))
    return out


def allclose(a, b, atol=1e-6) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: np.allclose(x, y, atol=atol), a, b)))
