"""MADDPG (Lowe et al. 2017) and MATD3 (Ackermann et al. 2019): deterministic decentralized tanh
actors with target actors, centralized critics with target critics, Polyak averaging.

MADDPG: one critic; the actor follows the deterministic policy gradient
``grad_theta_i J = E[grad_theta_i mu_i(o_i) grad_{a_i} Q_i(s, a_1..a_N)|a_i = mu_i(o_i)]``; robot i
alone plays its fresh action inside the joint action, as in MASAC's Eq. (9). MATD3 adds twin
critics with the minimum in the target, clipped Gaussian smoothing noise on the target actions, and
delays the actor and every target update by ``policy_delay`` critic updates (TD3's three changes).

Exploration (both): the deterministic action plus Gaussian noise whose std decays linearly from
``explore_noise`` to ``explore_noise_final`` over the budget, clipped to the action bound.
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
from flax import struct

from masac_jax.algos.common import (
    Algorithm,
    adam,
    bootstrapped_value,
    init_networks,
    lr_factor,
    make_actors,
    make_critics,
    masked_mean,
    polyak,
    sgd_step,
)
from masac_jax.buffer import Transition
from masac_jax.config import HParams, TrainConfig

__all__ = ["DDPGState", "exploration_std", "make_maddpg", "make_matd3", "smooth_actions"]


@struct.dataclass
class DDPGState:
    actor_params: Any  # leaves [A, ...]
    target_actor_params: Any  # leaves [A, ...]
    critic_params: Any  # leaves [H, ...], H = 1 (MADDPG) or 2 (MATD3)
    target_critic_params: Any  # leaves [H, ...]
    actor_opt: Any
    critic_opt: Any
    updates: jax.Array  # [] int32 critic updates taken
    actor_updates: jax.Array  # [] int32 actor (and, for MATD3, target) updates taken


def exploration_std(config: TrainConfig, env_steps: jax.Array) -> jax.Array:
    """The exploration noise std after ``env_steps`` world-steps (linear decay over the budget)."""
    frac = jnp.clip(env_steps / max(config.total_env_steps, 1), 0.0, 1.0)
    return config.explore_noise + frac * (config.explore_noise_final - config.explore_noise)


def smooth_actions(a: jax.Array, key: jax.Array, std: float, clip: float) -> jax.Array:
    """TD3's target policy smoothing: ``clip(a + clip(N(0, std), -clip, clip), -1, 1)``."""
    eps = jnp.clip(jax.random.normal(key, a.shape) * std, -clip, clip)
    return jnp.clip(a + eps, -1.0, 1.0)


def _make(config: TrainConfig, name: str, twin: bool) -> Algorithm:
    actors = make_actors(config, "deterministic")
    critics = make_critics(config, heads=2 if twin else 1)
    tx = adam(config.grad_clip)
    delay = config.policy_delay if twin else 1
    obs_dim = config.obs_dim

    def act(params, obs):
        return jnp.tanh(actors.apply(params, obs))

    def init(key: jax.Array, hp: HParams) -> DDPGState:
        actor_params, critic_params = init_networks(actors, critics, key, obs_dim)
        return DDPGState(
            actor_params=actor_params,
            target_actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            actor_opt=tx.init(actor_params),
            critic_opt=tx.init(critic_params),
            updates=jnp.zeros((), jnp.int32),
            actor_updates=jnp.zeros((), jnp.int32),
        )

    def explore(state: DDPGState, obs: jax.Array, key: jax.Array, env_steps) -> jax.Array:
        a = act(state.actor_params, obs)
        noise = jax.random.normal(key, a.shape) * exploration_std(config, env_steps)
        return jnp.clip(a + noise, -1.0, 1.0)

    def target_actions(state: DDPGState, obs: jax.Array, key: jax.Array) -> jax.Array:
        """Target-actor actions, smoothed (MATD3) by clipped Gaussian noise."""
        a = act(state.target_actor_params, obs)
        if not twin:
            return a
        return smooth_actions(a, key, config.target_noise, config.target_noise_clip)

    def critic_loss(critic_params, state: DDPGState, batch: Transition, key, hp: HParams):
        next_a = target_actions(state, batch.next_obs, key)
        q_next = critics.q(state.target_critic_params, batch.next_critic_input(), next_a)
        v = bootstrapped_value(batch, hp, config.collision_terminal, q_next.min(axis=0))
        target = batch.reward * hp.reward_scale + hp.gamma * v
        target = jax.lax.stop_gradient(target)  # [B, N]
        q = critics.q(critic_params, batch.critic_input(), batch.action)  # [H, B, N]
        loss = sum(masked_mean((q[h] - target) ** 2, batch.active) for h in range(q.shape[0]))
        return loss, {"critic_loss": loss, "q_mean": masked_mean(q.mean(0), batch.active)}

    def actor_loss(actor_params, critic_params, batch: Transition):
        """Deterministic policy gradient through the (first) critic, robot i's own action fresh."""
        a_new = act(actor_params, batch.obs)
        q = critics.q_own(critic_params, batch.critic_input(), batch.action, a_new)[0]
        return -masked_mean(q, batch.active)

    def update(state: DDPGState, batch: Transition, key: jax.Array, hp: HParams):
        lr = lr_factor(config, state.updates)
        (_, aux), g = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic_params, state, batch, key, hp
        )
        critic_params, critic_opt = sgd_step(
            tx, g, state.critic_opt, state.critic_params, lr * hp.lr_critic
        )

        def actor_step(_):
            loss, ga = jax.value_and_grad(actor_loss)(state.actor_params, critic_params, batch)
            actor_params, actor_opt = sgd_step(
                tx, ga, state.actor_opt, state.actor_params, lr * hp.lr_actor
            )
            targets = (
                polyak(actor_params, state.target_actor_params, config.tau),
                polyak(critic_params, state.target_critic_params, config.tau),
            )
            return (actor_params, actor_opt, *targets, jnp.int32(1)), loss

        def skip(_):
            kept = (state.actor_params, state.actor_opt, state.target_actor_params)
            return (*kept, state.target_critic_params, jnp.int32(0)), jnp.zeros(())

        if delay == 1:
            out, a_loss = actor_step(None)
        else:
            out, a_loss = jax.lax.cond(state.updates % delay == 0, actor_step, skip, None)
        actor_params, actor_opt, target_actor, target_critic, stepped = out
        new = DDPGState(
            actor_params=actor_params,
            target_actor_params=target_actor,
            critic_params=critic_params,
            target_critic_params=target_critic,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            updates=state.updates + 1,
            actor_updates=state.actor_updates + stepped,
        )
        return new, {**aux, "actor_loss": a_loss, "actor_updates": new.actor_updates}

    return Algorithm(
        name=name,
        init=init,
        explore=explore,
        update=update,
        actor_params=lambda s: s.actor_params,
        updates=lambda s: s.updates,
        actors=actors,
    )


def make_maddpg(config: TrainConfig) -> Algorithm:
    """MADDPG for ``config`` (one critic, no smoothing, no delay)."""
    return _make(config, "maddpg", twin=False)


def make_matd3(config: TrainConfig) -> Algorithm:
    """MATD3 for ``config`` (twin critics, target smoothing, ``policy_delay``)."""
    return _make(config, "matd3", twin=True)
