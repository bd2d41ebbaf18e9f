"""The learner interface the trainer drives, and MASAC as its first implementation.

An ``Algorithm`` bundles pure functions: ``init`` (parameters and optimizer states), ``explore``
(behaviour actions), ``update`` (one gradient step on a mini-batch) and ``deterministic`` (the
evaluation policy). The trainer, replay buffer, evaluation and checkpoints only see this
interface, so other CTDE learners (MADDPG, MATD3, MAAC) plug in by providing their own networks
and losses.
"""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax
from flax import struct

from masac_jax.buffer import Transition
from masac_jax.config import HParams, TrainConfig
from masac_jax.losses import make_losses
from masac_jax.networks import ActorCritic

__all__ = ["Algorithm", "MASACState", "make_masac", "make_network"]


class Algorithm(NamedTuple):
    init: Callable[[jax.Array, HParams], Any]
    explore: Callable[[Any, jax.Array, jax.Array], jax.Array]
    update: Callable[[Any, Transition, jax.Array, HParams], tuple[Any, dict[str, jax.Array]]]
    actor_params: Callable[[Any], Any]
    deterministic: Callable[[Any, jax.Array], jax.Array]
    network: ActorCritic


@struct.dataclass
class MASACState:
    actor_params: Any  # leaves [A, ...], A = N actors (1 if shared)
    critic_params: Any  # leaves [2, ...] twin critics
    target_critic_params: Any  # leaves [2, ...]
    log_alpha: jax.Array  # [N] per-robot log temperature
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    updates: jax.Array  # [] int32 gradient steps taken


def make_network(config: TrainConfig, obs_dim: int, gstate_dim: int) -> ActorCritic:
    return ActorCritic(
        num_robots=config.num_robots,
        obs_dim=obs_dim,
        gstate_dim=gstate_dim,
        actor_hidden=config.actor_hidden,
        critic_hidden=config.critic_hidden,
        critic_mode=config.critic_mode,
        share_actor=config.share_actor_params,
        log_std_min=config.log_std_min,
        log_std_max=config.log_std_max,
    )


def _adam(grad_clip: float) -> optax.GradientTransformation:
    """Adam direction; the (traced) step size is applied by ``_step``."""
    parts = [optax.clip_by_global_norm(grad_clip)] if grad_clip > 0 else []
    return optax.chain(*parts, optax.scale_by_adam())


def _step(tx, grads, opt_state, params, lr):
    updates, opt_state = tx.update(grads, opt_state, params)
    params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state


def make_masac(config: TrainConfig, obs_dim: int, gstate_dim: int) -> Algorithm:
    """MASAC (Algorithm 1): twin centralized critics, decentralized actors, per-robot alpha."""
    net = make_network(config, obs_dim, gstate_dim)
    critic_loss, actor_loss, alpha_loss = make_losses(
        net, config.critic_mode, config.entropy_target
    )
    tx = _adam(config.grad_clip)
    tx_alpha = optax.scale_by_adam()
    n = config.num_robots

    def init(key: jax.Array, hp: HParams) -> MASACState:
        actor_params, critic_params = net.init(key)
        log_alpha = jnp.full((n,), jnp.log(hp.alpha_init), jnp.float32)
        return MASACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=critic_params,
            log_alpha=log_alpha,
            actor_opt=tx.init(actor_params),
            critic_opt=tx.init(critic_params),
            alpha_opt=tx_alpha.init(log_alpha),
            updates=jnp.zeros((), jnp.int32),
        )

    def explore(state: MASACState, obs: jax.Array, key: jax.Array) -> jax.Array:
        return net.sample(state.actor_params, obs, key)[0]

    def update(state: MASACState, batch: Transition, key: jax.Array, hp: HParams):
        kc, ka = jax.random.split(key)
        (_, c_aux), c_grad = jax.value_and_grad(critic_loss, has_aux=True)(
            state.critic_params,
            state.target_critic_params,
            state.actor_params,
            state.log_alpha,
            batch,
            kc,
            hp,
        )
        critic_params, critic_opt = _step(
            tx, c_grad, state.critic_opt, state.critic_params, hp.lr_critic
        )

        def actor_and_alpha(_):
            (_, a_aux), a_grad = jax.value_and_grad(actor_loss, has_aux=True)(
                state.actor_params, critic_params, state.log_alpha, batch, ka
            )
            actor_params, actor_opt = _step(
                tx, a_grad, state.actor_opt, state.actor_params, hp.lr_actor
            )
            (_, l_aux), l_grad = jax.value_and_grad(alpha_loss, has_aux=True)(
                state.log_alpha, a_aux["logp"]
            )
            log_alpha, alpha_opt = _step(
                tx_alpha, l_grad, state.alpha_opt, state.log_alpha, hp.lr_alpha
            )
            aux = {"actor_loss": a_aux["actor_loss"], "entropy": a_aux["entropy"], **l_aux}
            return (actor_params, actor_opt, log_alpha, alpha_opt), aux

        if config.actor_delay == 1:
            (actor_params, actor_opt, log_alpha, alpha_opt), a_aux = actor_and_alpha(None)
        else:

            def skip(_):
                zeros = {
                    "actor_loss": jnp.zeros(()),
                    "entropy": jnp.zeros((n,)),
                    "alpha_loss": jnp.zeros(()),
                }
                return (
                    state.actor_params,
                    state.actor_opt,
                    state.log_alpha,
                    state.alpha_opt,
                ), zeros

            (actor_params, actor_opt, log_alpha, alpha_opt), a_aux = jax.lax.cond(
                state.updates % config.actor_delay == 0, actor_and_alpha, skip, None
            )
        target = optax.incremental_update(critic_params, state.target_critic_params, config.tau)
        new = MASACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=target,
            log_alpha=log_alpha,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            alpha_opt=alpha_opt,
            updates=state.updates + 1,
        )
        metrics = {**c_aux, **a_aux, "alpha": jnp.exp(log_alpha)}
        return new, metrics

    return Algorithm(
        init=init,
        explore=explore,
        update=update,
        actor_params=lambda s: s.actor_params,
        deterministic=net.deterministic,
        network=net,
    )
