"""The fused training program: ``make_train(config)`` -> a pure ``train(key, hparams)``.

One *iteration* steps all ``num_envs`` worlds ``steps_per_iter`` times (behaviour actions,
auto-reset, buffer writes) and then takes ``updates_per_iter`` gradient steps; a *chunk* is a
``lax.scan`` of ``iters_per_chunk`` iterations. Everything inside a chunk is one XLA program, so it
``jit``-s and ``vmap``-s over seeds and traced ``HParams`` alike. The host loop (experiments.train)
calls ``chunk`` repeatedly and does progress, evaluation and checkpoints in between.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
from flax import struct

from envs import EnvParams, EnvState, MultiRobotEnv
from masac_jax.algos import Algorithm, make_algorithm
from masac_jax.algos.common import polyak
from masac_jax.buffer import BufferState, Transition, buffer_add, buffer_init, buffer_sample
from masac_jax.config import HParams, TrainConfig
from masac_jax.evaluate import evaluate_case

__all__ = ["AveragedTrainState", "TrainState", "Trainer", "make_train"]


@struct.dataclass
class TrainState:
    """The whole training state of one seed: everything a checkpoint must hold."""

    algo: Any  # learner parameters, targets, optimizer states, temperatures
    buffer: BufferState  # replay memory
    env_state: EnvState  # leaves [E, ...] the worlds
    obs: jax.Array  # [E, N, obs_dim] current observations
    key: jax.Array  # [2] uint32 PRNG key
    env_steps: jax.Array  # [] int32 world-steps taken (E per vectorized step)
    iters: jax.Array  # [] int32 iterations done, warm-up included
    ep_return: jax.Array  # [E] running team return of the current episodes
    ep_reached: jax.Array  # [E, N] robot has reached its goal in the current episode
    ep_collided: jax.Array  # [E] some pair collided in the current episode


@struct.dataclass
class AveragedTrainState(TrainState):
    """``TrainState`` with ``TrainConfig.actor_average``'s average of the actor; without it the
    state is a plain ``TrainState``, so that checkpoints written before the field existed keep
    their tree."""

    actor_avg: Any  # leaves as the learner's actor parameters


class Trainer(NamedTuple):
    config: TrainConfig
    algorithm: Algorithm
    init: Callable[[jax.Array, HParams], TrainState]
    warmup: Callable[[TrainState, HParams], TrainState]
    chunk: Callable[[TrainState, HParams], tuple[TrainState, dict[str, jax.Array]]]
    train: Callable[[jax.Array, HParams], tuple[TrainState, dict[str, jax.Array]]]
    evaluate: Callable[[TrainState], dict[str, jax.Array]]
    world: Callable[[HParams, jax.Array], EnvParams]
    """The training world after a number of world-steps (the penalty curriculum applied)."""
    learner: Callable[[HParams, jax.Array], HParams]
    """The learner's hyper-parameters after a number of world-steps (the collision value ramped
    in)."""
    policy_params: Callable[[TrainState], Any]
    """The actor parameters a ``Policy`` keeps: the average with ``actor_average``, else the
    learner's latest actor."""


def make_train(
    config: TrainConfig,
    make: Callable[[TrainConfig], Algorithm] = make_algorithm,
) -> Trainer:
    """Builds the pure training functions for ``config`` (validated here, before any tracing)."""
    config.validate()
    env = MultiRobotEnv()
    p = config.env
    n, e = config.num_robots, config.num_envs
    algo = make(config)

    def init(key: jax.Array, hp: HParams) -> TrainState:
        k_algo, k_env, k_run = jax.random.split(key, 3)
        obs, env_state = env.reset_batch(k_env, world(hp, jnp.zeros((), jnp.int32)), e)
        z = jnp.zeros((n, 2))
        example = Transition(
            obs=obs[0],
            action=z,
            reward=jnp.zeros((n,)),
            next_obs=obs[0],
            terminated=jnp.zeros((), bool),
            pos=z,
            vel=z,
            next_pos=z,
            next_vel=z,
            goal=z,
            active=jnp.zeros((n,), bool),
        )
        algo_state = algo.init(k_algo, hp)
        fields = {}
        if config.actor_average:
            fields["actor_avg"] = algo.actor_params(algo_state)
        return (AveragedTrainState if config.actor_average else TrainState)(
            algo=algo_state,
            buffer=buffer_init(example, config.capacity),
            env_state=env_state,
            obs=obs,
            key=k_run,
            env_steps=jnp.zeros((), jnp.int32),
            iters=jnp.zeros((), jnp.int32),
            ep_return=jnp.zeros((e,)),
            ep_reached=jnp.zeros((e, n), bool),
            ep_collided=jnp.zeros((e,), bool),
            **fields,
        )

    def world(hp: HParams, env_steps: jax.Array):
        """The training world at ``env_steps``: the penalty curriculum applied to ``hp.env``, and
        no lane scene before ``lane_from_env_steps``."""
        e = hp.env
        if config.lane_from_env_steps:
            later = env_steps >= config.lane_from_env_steps
            e = e.replace(lane_fraction=jnp.where(later, e.lane_fraction, 0.0))
        if not config.curriculum_env_steps:
            return e
        frac = jnp.clip(env_steps / config.curriculum_env_steps, 0.0, 1.0)
        mix = lambda a, b: a + frac * (b - a)
        return e.replace(
            collision_penalty=mix(e.collision_penalty, config.final_collision_penalty),
            margin_penalty=mix(e.margin_penalty, config.final_margin_penalty),
            margin_slope=mix(e.margin_slope, config.final_margin_slope),
        )

    def learner(hp: HParams, env_steps: jax.Array) -> HParams:
        """The learner's hyper-parameters at ``env_steps``: the collision value ramped in."""
        if not config.collision_value_env_steps:
            return hp
        frac = jnp.clip(env_steps / config.collision_value_env_steps, 0.0, 1.0)
        return hp.replace(collision_value=frac * hp.collision_value)

    def env_step(ts: TrainState, hp: HParams, learn: bool):
        pe = world(hp, ts.env_steps)
        key, k_act, k_env = jax.random.split(ts.key, 3)
        if learn:
            action = algo.explore(ts.algo, ts.obs, k_act, ts.env_steps)
        else:
            action = jax.random.uniform(k_act, (e, n, 2), minval=-1.0, maxval=1.0)
        obs, env_state, reward, term, trunc, info = env.step_batch(k_env, ts.env_state, action, pe)
        final = info["final_state"]  # the step's result, before any auto-reset
        tr = Transition(
            obs=ts.obs,
            action=action,
            reward=reward,
            next_obs=info["final_obs"],
            terminated=(term | trunc) if config.time_limit_terminal else term,
            pos=ts.env_state.pos,
            vel=ts.env_state.vel,
            next_pos=final.pos,
            next_vel=final.vel,
            goal=ts.env_state.goal,
            active=ts.env_state.active,
        )
        done = term | trunc
        ep_return = ts.ep_return + reward.sum(-1)
        ep_reached = ts.ep_reached | info["reached"]
        ep_collided = ts.ep_collided | (info["collision_pairs"] > 0)
        stats = {
            "episodes": done.sum(),
            "return": jnp.sum(jnp.where(done, ep_return, 0.0)),
            "success": jnp.sum(done & (ep_reached | ~final.active).all(-1)),
            "collision_episodes": jnp.sum(done & ep_collided),
        }
        ts = ts.replace(
            buffer=buffer_add(ts.buffer, tr),
            env_state=env_state,
            obs=obs,
            key=key,
            env_steps=ts.env_steps + e,
            ep_return=jnp.where(done, 0.0, ep_return),
            ep_reached=jnp.where(done[:, None], False, ep_reached),
            ep_collided=jnp.where(done, False, ep_collided),
        )
        return ts, stats

    def iteration(ts: TrainState, hp: HParams, learn: bool):
        ts, stats = jax.lax.scan(
            lambda c, _: env_step(c, hp, learn), ts, None, length=config.steps_per_iter
        )
        stats = jax.tree.map(lambda x: x.sum(0), stats)
        if not learn:
            return ts.replace(iters=ts.iters + 1), (stats, {})

        def one_update(carry, _):
            algo_state, key = carry
            key, k_s, k_u = jax.random.split(key, 3)
            batch = buffer_sample(ts.buffer, k_s, config.batch_size)
            algo_state, m = algo.update(algo_state, batch, k_u, hp)
            return (algo_state, key), m

        key, k_up = jax.random.split(ts.key)
        hp = learner(hp, ts.env_steps)
        (algo_state, _), m = jax.lax.scan(
            one_update, (ts.algo, k_up), None, length=config.updates_per_iter
        )
        m = jax.tree.map(lambda x: x.mean(0), m)
        ts = ts.replace(algo=algo_state, key=key, iters=ts.iters + 1)
        if config.actor_average:
            avg = polyak(algo.actor_params(algo_state), ts.actor_avg, config.actor_average)
            ts = ts.replace(actor_avg=avg)
        return ts, (stats, m)

    def warmup(ts: TrainState, hp: HParams) -> TrainState:
        if config.warmup_iters == 0:
            return ts
        ts, _ = jax.lax.scan(
            lambda c, _: iteration(c, hp, False), ts, None, length=config.warmup_iters
        )
        return ts

    def chunk(ts: TrainState, hp: HParams) -> tuple[TrainState, dict[str, jax.Array]]:
        ts, (stats, m) = jax.lax.scan(
            lambda c, _: iteration(c, hp, True), ts, None, length=config.iters_per_chunk
        )
        stats = jax.tree.map(lambda x: x.sum(0), stats)
        episodes = jnp.maximum(stats["episodes"], 1)
        metrics = {
            "env_steps": ts.env_steps,
            "updates": algo.updates(ts.algo),
            "episodes": stats["episodes"],
            "return": stats["return"] / episodes,
            "success": stats["success"] / episodes,
            "collision_episodes": stats["collision_episodes"] / episodes,
            **{k: v.mean(0) for k, v in m.items()},
        }
        return ts, metrics

    def train(key: jax.Array, hp: HParams) -> tuple[TrainState, dict[str, jax.Array]]:
        ts = warmup(init(key, hp), hp)
        return jax.lax.scan(lambda c, _: chunk(c, hp), ts, None, length=config.num_chunks)

    def policy_params(ts: TrainState) -> Any:
        return ts.actor_avg if config.actor_average else algo.actor_params(ts.algo)

    def evaluate_state(ts: TrainState) -> dict[str, jax.Array]:
        """Validation metrics of ``policy_params``: each of ``config.eval_cases`` (keys
        ``case/metric``), their means (plain metric names) and ``score``, the mean of success
        minus collision share."""
        actor = policy_params(ts)
        controller = lambda k, obs, s: algo.actors.deterministic(actor, obs)
        out: dict[str, jax.Array] = {}
        per_case = [
            evaluate_case(controller, c, p, config.eval_episodes, split="val")
            for c in config.eval_cases
        ]
        for name, m in zip(config.eval_cases, per_case, strict=True):
            out.update({f"{name}/{k}": v for k, v in m.items()})
        for k in per_case[0]:
            out[k] = jnp.mean(jnp.stack([m[k] for m in per_case]))
        out["score"] = out["success"] - out["collision_episode"]
        return out

    return Trainer(
        config, algo, init, warmup, chunk, train, evaluate_state, world, learner, policy_params
    )
