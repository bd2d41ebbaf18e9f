"""Pieces every learner shares: the algorithm interface, optimizer steps, Polyak averaging and
masked means over the active robot slots."""

from __future__ import annotations

from collections.abc import Callable
from typing import Any, NamedTuple

import jax
import jax.numpy as jnp
import optax

from envs.world import pairwise_distance
from masac_jax.buffer import Transition
from masac_jax.config import HParams, TrainConfig
from masac_jax.networks import Actors, Critics

__all__ = [
    "Algorithm",
    "adam",
    "bootstrap_mask",
    "bootstrapped_value",
    "collided",
    "make_actors",
    "make_critics",
    "masked_mean",
    "per_slot_mean",
    "polyak",
    "sgd_step",
]


class Algorithm(NamedTuple):
    """A CTDE learner as the trainer drives it; every function is pure.

    ``init(key, hp) -> state``; ``explore(state, obs [..., N, d], key, env_steps) -> actions``
    (behaviour actions, e.g. sampled or noisy); ``update(state, batch, key, hp) -> (state,
    metrics)`` (one gradient step on a mini-batch; metrics are scalars or per-slot ``[N]``
    arrays, all logged); ``actor_params(state)`` (what a ``Policy`` keeps); ``updates(state)``
    (gradient steps taken); ``actors`` (the actor network, for ``deterministic`` evaluation
    actions and for saving the policy)."""

    name: str
    init: Callable[[jax.Array, HParams], Any]
    explore: Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]
    update: Callable[[Any, Transition, jax.Array, HParams], tuple[Any, dict[str, jax.Array]]]
    actor_params: Callable[[Any], Any]
    updates: Callable[[Any], jax.Array]
    actors: Actors


def collided(batch: Transition, hp: HParams) -> jax.Array:
    """``[B, N]`` True where active robot i ends the step with its centre closer than
    ``safe_distance`` to another active robot (the world's own collision test,
    ``envs.world.pairwise_distance``)."""
    dist = jax.vmap(pairwise_distance)(batch.next_pos, batch.active)  # [B, N, N]
    return jnp.any(dist < hp.env.safe_distance, -1) & batch.active


def bootstrap_mask(batch: Transition, hp: HParams, collision_terminal: bool) -> jax.Array:
    """``[B, N]`` 1 where robot i's TD target bootstraps from the next state, 0 where it does not.

    A true terminal (``batch.terminated``) never bootstraps; a time-limit truncation does. With
    ``collision_terminal`` a robot that ``collided`` does not bootstrap either: its target is the
    collision step's reward (plus what ``bootstrapped_value`` adds). The robot drives on in the
    world; only its value stops at the collision."""
    keep = jnp.broadcast_to(~batch.terminated[:, None], batch.active.shape)
    if collision_terminal:
        keep = keep & ~collided(batch, hp)
    return keep.astype(jnp.float32)


def bootstrapped_value(
    batch: Transition, hp: HParams, collision_terminal: bool, v_next: jax.Array, team: bool = False
) -> jax.Array:
    """What a TD target adds, discounted, to the step's reward: ``keep * v_next`` (Eq. (6)-(8);
    ``keep`` from ``bootstrap_mask``) and, for a robot that ``collided`` (with
    ``collision_terminal``), ``hp.collision_value * reward_scale - hp.collision_forfeit *
    max(v_next, 0)``: a fixed value, and a further share of the next state's value, so that a
    collision forfeits ``1 + collision_forfeit`` times what ending its bootstrap alone loses.

    ``v_next`` is ``[B, N]``, or ``[B, 1]`` with ``team``: the team stops bootstrapping when any
    robot collides, takes the fixed value once per colliding robot and the forfeit once."""
    keep = bootstrap_mask(batch, hp, collision_terminal)  # [B, N]
    if team:
        keep = keep.min(-1, keepdims=True)
    if not collision_terminal:
        return keep * v_next
    hit = collided(batch, hp)  # [B, N]
    fixed = jnp.where(hit, hp.collision_value * hp.reward_scale, 0.0)
    if team:
        fixed = fixed.sum(-1, keepdims=True)
        hit = hit.any(-1, keepdims=True)
    forfeit = jnp.where(hit, hp.collision_forfeit * jnp.maximum(v_next, 0.0), 0.0)
    return keep * v_next + fixed - forfeit


def make_actors(config: TrainConfig, kind: str) -> Actors:
    return Actors(
        kind,
        config.actor_hidden,
        1 if config.share_actor_params else config.num_robots,
        config.log_std_min,
        config.log_std_max,
        config.action_range,
    )


def make_critics(config: TrainConfig, heads: int) -> Critics:
    return Critics(
        config.critic,
        config.critic_hidden,
        config.num_robots,
        heads=heads,
        knn=config.critic_neighbors,
        attention_heads=config.attention_heads,
        embed=config.critic_embed,
        global_velocities=config.env.global_state_velocities,
    )


def init_networks(actors: Actors, critics: Critics, key: jax.Array, obs_dim: int):
    """``(actor_params, critic_params)`` of a learner, from one key."""
    ka, kc = jax.random.split(key)
    return actors.init(ka, obs_dim), critics.init(kc, obs_dim)


def soft_explore(actors: Actors) -> Callable[[Any, jax.Array, jax.Array, jax.Array], jax.Array]:
    """Behaviour actions of a stochastic actor: a sample of the current policy (no schedule)."""

    def explore(state: Any, obs: jax.Array, key: jax.Array, env_steps) -> jax.Array:
        del env_steps
        return actors.sample(state.actor_params, obs, key)[0]

    return explore


def adam(grad_clip: float) -> optax.GradientTransformation:
    """Adam's direction (optionally after a global-norm clip); the traced step size is applied
    by ``sgd_step`` so that learning rates can be ``vmap``-ed."""
    parts = [optax.clip_by_global_norm(grad_clip)] if grad_clip > 0 else []
    return optax.chain(*parts, optax.scale_by_adam())


def lr_factor(config: TrainConfig, updates: jax.Array) -> jax.Array:
    """Learning-rate multiplier after ``updates`` gradient updates: 1 until the update of world-step
    ``config.lr_decay_from_env_steps``, then linear to ``config.lr_final_fraction`` at
    ``config.total_updates``, then constant."""
    if config.lr_final_fraction == 1.0:
        return jnp.ones((), jnp.float32)
    learn = max(config.lr_decay_from_env_steps - config.warmup_env_steps, 0)
    start = learn / config.env_steps_per_iter * config.updates_per_iter
    span = max(config.total_updates - start, 1.0)
    done = jnp.clip((updates.astype(jnp.float32) - start) / span, 0.0, 1.0)
    return 1.0 - (1.0 - config.lr_final_fraction) * done


def sgd_step(tx, grads, opt_state, params, lr):
    updates, opt_state = tx.update(grads, opt_state, params)
    params = jax.tree.map(lambda p, u: p - lr * u, params, updates)
    return params, opt_state


def polyak(new: Any, target: Any, tau: float) -> Any:
    """``target <- tau new + (1 - tau) target``."""
    return optax.incremental_update(new, target, tau)


def masked_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """Mean of ``x`` over the entries where ``mask`` is set (0 if none)."""
    m = mask.astype(x.dtype)
    return jnp.sum(x * m) / jnp.maximum(m.sum(), 1.0)


def per_slot_mean(x: jax.Array, mask: jax.Array) -> jax.Array:
    """``[B, N]`` -> ``[N]``: each slot's mean over the batch rows where it is active."""
    m = mask.astype(x.dtype)
    return jnp.sum(x * m, 0) / jnp.maximum(m.sum(0), 1.0)
