"""MASAC (Algorithm 1 of the paper): twin centralized soft critics, decentralized tanh-Gaussian
actors, one auto-tuned temperature per robot slot, Eq. (6)-(10) and (14).

With a local critic (``knn``, ``deepsets``, ``attention``) each robot's Q is trained on its own
reward with its own temperature in the entropy bonus; ``per_robot`` is the same with one head per
robot of a global critic; ``team`` trains one Q of the summed reward with the summed entropy bonus
(the text's "total Q values" reading). In the actor loss, robot i's fresh reparameterized action
replaces only its own entry of the stored joint action (Eq. (9)). SAC's next actions are
re-sampled from the current actors (Eq. (7)); no target actors.

"Per robot" with padded slots: slot i has its own temperature, trained only on the samples where
slot i holds a robot (so slots that a small team leaves empty keep theirs unchanged).
"""

from __future__ import annotations

from typing import Any

import jax
import jax.numpy as jnp
import optax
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
    per_slot_mean,
    polyak,
    sgd_step,
    soft_explore,
)
from masac_jax.buffer import Transition
from masac_jax.config import HParams, TrainConfig
from masac_jax.networks import Actors, Critics

__all__ = ["MASACState", "make_losses", "make_masac"]


@struct.dataclass
class MASACState:
    actor_params: Any  # leaves [A, ...], A = 1 shared actor or one per slot
    critic_params: Any  # leaves [2, ...] twin critics
    target_critic_params: Any  # leaves [2, ...]
    log_alpha: jax.Array  # [N] per-slot log temperature
    actor_opt: Any
    critic_opt: Any
    alpha_opt: Any
    updates: jax.Array  # [] int32 gradient steps taken


def make_losses(
    actors: Actors, critics: Critics, target_entropy: float, collision_terminal: bool = False
):
    """Returns ``(critic_loss, actor_loss, alpha_loss)``, each ``(...) -> (loss, aux)``."""
    team = critics.kind == "team"

    def critic_loss(critic_params, target_params, actor_params, log_alpha, batch, key, hp):
        """Eq. (6)-(8): twin soft TD error against the min of the target twins."""
        alpha = jnp.exp(log_alpha)  # [N]
        m = batch.active
        next_a, next_logp = actors.sample(actor_params, batch.next_obs, key)  # [B,N,2], [B,N]
        q_next = critics.q(target_params, batch.next_critic_input(), next_a).min(axis=0)
        reward = batch.reward * hp.reward_scale  # [B, N]
        if team:  # one value of the summed reward and the summed entropy bonus
            ent = jnp.sum(jnp.where(m, alpha * next_logp, 0.0), -1, keepdims=True)
            soft_v = q_next[:, :1] - ent
            reward = jnp.sum(jnp.where(m, reward, 0.0), -1, keepdims=True)
            v = bootstrapped_value(batch, hp, collision_terminal, soft_v, team=True)
            target = reward + hp.gamma * v  # [B, 1]
            q = critics.q(critic_params, batch.critic_input(), batch.action)[..., :1]
            mask = jnp.ones_like(target, bool)
        else:
            v = bootstrapped_value(batch, hp, collision_terminal, q_next - alpha * next_logp)
            target = reward + hp.gamma * v  # [B, N]
            q = critics.q(critic_params, batch.critic_input(), batch.action)  # [2, B, N]
            mask = m
        target = jax.lax.stop_gradient(target)
        loss = sum(masked_mean((q[h] - target) ** 2, mask) for h in range(q.shape[0]))
        return loss, {"critic_loss": loss, "q_mean": masked_mean(q.mean(0), mask)}

    def actor_loss(actor_params, critic_params, log_alpha, batch, key):
        """Eq. (9): ``alpha_i log pi_i(f(eps; o_i)) - Q_i(s, a_{-i}, f(eps; o_i))``."""
        alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))  # [N]
        a_new, logp = actors.sample(actor_params, batch.obs, key)  # [B,N,2], [B,N]
        q = critics.q_own(critic_params, batch.critic_input(), batch.action, a_new).min(axis=0)
        loss = masked_mean(alpha * logp - q, batch.active)
        entropy = per_slot_mean(-logp, batch.active)
        return loss, {"actor_loss": loss, "entropy": entropy, "logp": logp}

    def alpha_loss(log_alpha, logp, active):
        """Eq. (14) on ``log alpha_i``: ``-log alpha_i (log pi_i + H_target)``, per slot."""
        lp = jax.lax.stop_gradient(logp)  # [B, N]
        loss = -jnp.sum(log_alpha * per_slot_mean(lp + target_entropy, active))
        return loss, {"alpha_loss": loss}

    return critic_loss, actor_loss, alpha_loss


def make_masac(config: TrainConfig) -> Algorithm:
    """MASAC for ``config`` (Algorithm 1)."""
    actors = make_actors(config, "gaussian")
    critics = make_critics(config, heads=2)
    critic_loss, actor_loss, alpha_loss = make_losses(
        actors, critics, config.entropy_target, config.collision_terminal
    )
    tx = adam(config.grad_clip)
    tx_alpha = optax.scale_by_adam()
    n = config.num_robots
    obs_dim = config.obs_dim

    def init(key: jax.Array, hp: HParams) -> MASACState:
        actor_params, critic_params = init_networks(actors, critics, key, obs_dim)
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

    explore = soft_explore(actors)

    def update(state: MASACState, batch: Transition, key: jax.Array, hp: HParams):
        lr = lr_factor(config, state.updates)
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
        critic_params, critic_opt = sgd_step(
            tx, c_grad, state.critic_opt, state.critic_params, lr * hp.lr_critic
        )

        def actor_and_alpha(_):
            (_, a_aux), a_grad = jax.value_and_grad(actor_loss, has_aux=True)(
                state.actor_params, critic_params, state.log_alpha, batch, ka
            )
            actor_params, actor_opt = sgd_step(
                tx, a_grad, state.actor_opt, state.actor_params, lr * hp.lr_actor
            )
            (_, l_aux), l_grad = jax.value_and_grad(alpha_loss, has_aux=True)(
                state.log_alpha, a_aux["logp"], batch.active
            )
            log_alpha, alpha_opt = sgd_step(
                tx_alpha, l_grad, state.alpha_opt, state.log_alpha, hp.lr_alpha
            )
            aux = {"actor_loss": a_aux["actor_loss"], "entropy": a_aux["entropy"], **l_aux}
            return (actor_params, actor_opt, log_alpha, alpha_opt), aux

        def skip(_):
            zeros = {"actor_loss": jnp.zeros(()), "entropy": jnp.zeros((n,))}
            kept = (state.actor_params, state.actor_opt, state.log_alpha, state.alpha_opt)
            return kept, {**zeros, "alpha_loss": jnp.zeros(())}

        if config.actor_delay == 1:
            (actor_params, actor_opt, log_alpha, alpha_opt), a_aux = actor_and_alpha(None)
        else:
            (actor_params, actor_opt, log_alpha, alpha_opt), a_aux = jax.lax.cond(
                state.updates % config.actor_delay == 0, actor_and_alpha, skip, None
            )
        new = MASACState(
            actor_params=actor_params,
            critic_params=critic_params,
            target_critic_params=polyak(critic_params, state.target_critic_params, config.tau),
            log_alpha=log_alpha,
            actor_opt=actor_opt,
            critic_opt=critic_opt,
            alpha_opt=alpha_opt,
            updates=state.updates + 1,
        )
        return new, {**c_aux, **a_aux, "alpha": jnp.exp(log_alpha)}

    return Algorithm(
        name="masac",
        init=init,
        explore=explore,
        update=update,
        actor_params=lambda s: s.actor_params,
        updates=lambda s: s.updates,
        actors=actors,
    )
