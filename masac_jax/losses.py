"""MASAC loss factories, Eq. (6)-(9) and (14) of the paper.

``critic_mode="per_robot"`` keeps one Q head per robot trained on its own reward ``r_i`` with its
own temperature in the entropy bonus (Eq. (6)-(7) read with Algorithm 1's per-robot critics
``theta_i``); ``"ego"`` is the same per-robot Q with one network shared by all robots, each
evaluating it on the joint input reordered so that it comes first; ``"team"`` trains one Q of the
summed reward with the summed entropy bonus (the text's "total Q values" reading). In the actor
loss, robot i's fresh reparameterized action replaces only its own entry of the stored joint
action (Eq. (9)).
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp

from masac_jax.buffer import Transition
from masac_jax.config import HParams
from masac_jax.networks import ActorCritic

__all__ = ["make_losses"]

LossFn = Callable[..., tuple[jax.Array, dict[str, jax.Array]]]


def make_losses(
    net: ActorCritic, critic_mode: str, target_entropy: float
) -> tuple[LossFn, LossFn, LossFn]:
    """Returns ``(critic_loss, actor_loss, alpha_loss)``, each ``(...) -> (loss, aux)``."""
    team = critic_mode == "team"

    def critic_loss(
        critic_params, target_params, actor_params, log_alpha, batch: Transition, key, hp: HParams
    ):
        """Eq. (6)-(8): twin soft TD error against the min of the target twins."""
        alpha = jnp.exp(log_alpha)  # [N]
        next_a, next_logp = net.sample(actor_params, batch.next_obs, key)  # [B,N,2], [B,N]
        q_next = net.q_all(target_params, batch.next_gstate, batch.next_obs, next_a)  # [2,B,H]
        q_next = q_next.min(axis=0)  # [B, H]
        reward = batch.reward * hp.reward_scale  # [B, N]
        if team:
            soft_v = q_next[:, 0] - jnp.sum(alpha * next_logp, axis=-1)  # [B]
            reward = reward.sum(axis=-1)
            mask = 1.0 - batch.terminated.astype(jnp.float32)
        else:
            soft_v = q_next - alpha * next_logp  # [B, N]
            mask = (1.0 - batch.terminated.astype(jnp.float32))[:, None]
        target = jax.lax.stop_gradient(reward + hp.gamma * mask * soft_v)
        q = net.q_all(critic_params, batch.gstate, batch.obs, batch.action)  # [2, B, H]
        q = q[..., 0] if team else q
        loss = jnp.mean(jnp.sum((q - target[None]) ** 2, axis=0))
        return loss, {"critic_loss": loss, "q_mean": q.mean()}

    def actor_loss(actor_params, critic_params, log_alpha, batch: Transition, key):
        """Eq. (9): ``alpha_i log pi_i(f(eps; o_i)) - Q(s, o, a_{-i}, f(eps; o_i))`` per robot."""
        alpha = jax.lax.stop_gradient(jnp.exp(log_alpha))  # [N]
        a_new, logp = net.sample(actor_params, batch.obs, key)  # [B,N,2], [B,N]
        n = a_new.shape[-2]
        q_i = []
        for i in range(n):  # robot i's fresh action replaces only its own stored one
            joint = batch.action.at[:, i].set(a_new[:, i])
            q_i.append(net.q_of(critic_params, batch.gstate, batch.obs, joint, i).min(axis=0))
        q_i = jnp.stack(q_i)  # [N, B]
        per_robot = jnp.mean(alpha[:, None] * logp.T - q_i, axis=1)  # [N]
        loss = per_robot.sum()
        return loss, {"actor_loss": loss, "entropy": -logp.mean(axis=0), "logp": logp}

    def alpha_loss(log_alpha, logp):
        """Eq. (14) on ``log alpha_i``: ``-log alpha_i (log pi_i + H_target)``, per robot."""
        lp = jax.lax.stop_gradient(logp)  # [B, N]
        loss = -jnp.mean(log_alpha[None] * (lp + target_entropy), axis=0).sum()
        return loss, {"alpha_loss": loss}

    return critic_loss, actor_loss, alpha_loss
