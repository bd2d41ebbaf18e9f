"""MAAC (Iqbal & Sha 2019): soft decentralized actors with an attention critic and a
counterfactual baseline, on the shared trainer.

* Critic: ``Q_i = f(e_i, x_i)``, ``x_i`` multi-head attention over the other active robots'
  observation-action encodings (``networks.AttentionCritic``, projections shared by all robots),
  one critic plus a Polyak target; its gradient is clipped to ``10 N`` (the authors' value).
* Soft targets with the *target* actors' next actions (as in the authors' code), temperature fixed
  at ``alpha_init`` (the authors use ``1 / reward_scale = 0.01``; no auto-tuning).
* Actor: the likelihood-ratio gradient of the advantage against the counterfactual baseline
  ``b_i = E_{a'_i ~ pi_i} Q_i(o, (a'_i, a_-i))``, estimated with ``maac_action_samples`` own
  actions (the original sums over discrete actions), with the entropy term:
  ``loss = E[log pi_i(a_i) * sg(alpha log pi_i(a_i) - (Q_i - b_i))]``; gradient clipped to
  ``maac_policy_grad_clip``. The discrete-policy logit regularizer of the original is dropped.
"""

from __future__ import annotations

from typing import Any

import distrax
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
    soft_explore,
)
from masac_jax.buffer import Transition
from masac_jax.config import HParams, TrainConfig

__all__ = ["MAACState", "make_maac", "make_maac_losses"]


@struct.dataclass
class MAACState:
    actor_params: Any  # leaves [A, ...]
    target_actor_params: Any  # leaves [A, ...]
    critic_params: Any  # leaves [1, ...] one attention critic
    target_critic_params: Any  # leaves [1, ...]
    actor_opt: Any
    critic_opt: Any
    updates: jax.Array  # [] int32 gradient steps taken


def _sample_score(actors, params, obs, key):
    """Actions ``tanh(u)`` with ``u`` drawn and held fixed, and their log-probabilities whose
    gradient is the score function (it flows only through the Gaussian's mean and std)."""
    mean, log_std = actors.apply(params, obs)
    u = jax.lax.stop_gradient(mean + jnp.exp(log_std) * jax.random.normal(key, mean.shape))
    base = distrax.MultivariateNormalDiag(mean, jnp.exp(log_std)).log_prob(u)
    logp = base - jnp.sum(2.0 * (jnp.log(2.0) - u - jax.nn.softplus(-2.0 * u)), -1)
    return jnp.tanh(u), logp


def make_maac_losses(actors, critics, samples: int, collision_terminal: bool = False):
    """``(critic_loss, actor_loss, baseline)`` of MAAC."""

    def critic_loss(critic_params, state: MAACState, batch: Transition, key, hp: HParams):
        next_a, next_logp = actors.sample(state.target_actor_params, batch.next_obs, key)
        q_next = critics.q(state.target_critic_params, batch.next_critic_input(), next_a)[0]
        soft = q_next - hp.alpha_init * next_logp
        v = bootstrapped_value(batch, hp, collision_terminal, soft)
        target = batch.reward * hp.reward_scale + hp.gamma * v
        target = jax.lax.stop_gradient(target)
        q = critics.q(critic_params, batch.critic_input(), batch.action)[0]
        loss = masked_mean((q - target) ** 2, batch.active)
        return loss, {"critic_loss": loss, "q_mean": masked_mean(q, batch.active)}

    def baseline(critic_params, actor_params, batch: Transition, key) -> jax.Array:
        """``b_i``: robot i's Q averaged over ``samples`` of its own action, the others' stored
        actions fixed: ``[B, N]``."""
        inp = batch.critic_input()

        def one(k):
            a, _ = actors.sample(actor_params, batch.obs, k)
            return critics.q_own(critic_params, inp, batch.action, a)[0]

        return jnp.mean(jax.vmap(one)(jax.random.split(key, samples)), axis=0)

    def actor_loss(actor_params, critic_params, batch: Transition, key, hp: HParams):
        k_a, k_b = jax.random.split(key)
        a_new, logp = _sample_score(actors, actor_params, batch.obs, k_a)
        q = critics.q_own(critic_params, batch.critic_input(), batch.action, a_new)[0]
        b = baseline(critic_params, jax.lax.stop_gradient(actor_params), batch, k_b)
        adv = jax.lax.stop_gradient(hp.alpha_init * logp - (q - b))
        loss = masked_mean(logp * adv, batch.active)
        return loss, {"actor_loss": loss, "advantage": masked_mean(q - b, batch.active)}

    return critic_loss, actor_loss, baseline


def make_maac(config: TrainConfig) -> Algorithm:
    """MAAC for ``config`` (``critic`` must be ``attention``)."""
    actors = make_actors(config, "gaussian")
    critics = make_critics(config, heads=1)
    critic_loss, actor_loss, _ = make_maac_losses(
        actors, critics, config.maac_action_samples, config.collision_terminal
    )
    tx_critic = adam(10.0 * config.num_robots)
    tx_actor = adam(config.maac_policy_grad_clip)
    obs_dim = config.obs_dim

    def init(key: jax.Array, hp: HParams) -> MAACState:
        actor_params, critic_params = init_networks(actors, critics, key, obs_dim)
        return MAACState(
            actor_params=actor_params,
            target_actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            actor_opt=tx_actor.init(actor_params),
            critic_opt=tx_critic.init(critic_params),
            updates=jnp.zeros((), jnp.int32),
        )

    explore = soft_explore(actors)

    def update(state: MAACState, batch: Transition, key: jax.Array, hp: HParams):
        lr = lr_factor(config, state.updates)
        kc, ka = jax.random.split(key)
        (_, c_aux), gc = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic_params, state, batch, kc, hp
        )
        critic_params, critic_opt = sgd_step(
            tx_critic, gc, state.critic_opt, state.critic_params, lr * hp.lr_critic
        )
        (_, a_aux), ga = jax.value_and_grad(actor_loss, has_aux=True)(
            state.actor_params, critic_params, batch, ka, hp
        )
        actor_params, actor_opt = sgd_step(
            tx_actor, ga, state.actor_opt, state.actor_params, lr * hp.lr_actor
        )
        new = MAACState(
            actor_params=actor_params,
            target_actor_params=polyak(actor_params, state.target_actor_params, config.tau),
            critic_params=critic_params,
            target_critic_params=polyak(critic_params, state.target_critic_params, config.tau),
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            updates=state.updates + 1,
        )
        return new, {**c_aux, **a_aux}

    return Algorithm(
        name="maac",
        init=init,
        explore=explore,
        update=update,
        actor_params=lambda s: s.actor_params,
        updates=lambda s: s.updates,
        actors=actors,
    )
