"""Batched evaluation rollouts and the paper's Table III metrics.

A *controller* is any ``controller(key, obs, state) -> action [N, 2]`` for one world (learned
policies read only ``obs``; ORCA reads the full ``state``: perfect sensing). Rollouts run
``episode_length`` steps without auto-reset, ``vmap``-ed over scenarios.
"""

from __future__ import annotations

from collections.abc import Callable

import jax
import jax.numpy as jnp
from flax import struct

from envs import EnvParams, EnvState, MultiRobotEnv, scenarios

__all__ = ["EVAL_SEED", "Rollout", "episode_metrics", "evaluate", "eval_scenes", "rollout"]

Controller = Callable[[jax.Array, jax.Array, EnvState], jax.Array]

# Evaluation scenes come from their own root key, disjoint from every training key
# (training keys are PRNGKey(seed + s) and their splits).
EVAL_SEED = 20_221_017


@struct.dataclass
class Rollout:
    pos: jax.Array  # [T+1, N, 2] positions, start included
    vel: jax.Array  # [T+1, N, 2]
    goal: jax.Array  # [N, 2]
    action: jax.Array  # [T, N, 2]
    reward: jax.Array  # [T, N]
    reached: jax.Array  # [T, N] within goal_radius after step t
    collision_pairs: jax.Array  # [T] pairs closer than safe_distance after step t
    min_distance: jax.Array  # [T] smallest pairwise distance after step t


def rollout(
    controller: Controller,
    starts: jax.Array,
    goals: jax.Array,
    params: EnvParams,
    key: jax.Array,
    num_steps: int | None = None,
) -> Rollout:
    """One episode of ``num_steps`` (default ``episode_length``) steps from a given scene."""
    env = MultiRobotEnv()
    obs, state = env._start(starts, goals, params)
    steps = params.episode_length if num_steps is None else num_steps

    def body(carry, k):
        obs, state = carry
        ka, ks = jax.random.split(k)
        action = controller(ka, obs, state)
        obs, new, reward, _, _, info = env.step_env(ks, state, action, params)
        out = (
            new.pos,
            new.vel,
            action,
            reward,
            info["reached"],
            info["collision_pairs"],
            info["min_distance"],
        )
        return (obs, new), out

    _, (pos, vel, act, rew, reached, pairs, mind) = jax.lax.scan(
        body, (obs, state), jax.random.split(key, steps)
    )
    return Rollout(
        pos=jnp.concatenate([state.pos[None], pos]),
        vel=jnp.concatenate([state.vel[None], vel]),
        goal=state.goal,
        action=act,
        reward=rew,
        reached=reached,
        collision_pairs=pairs,
        min_distance=mind,
    )


def episode_metrics(r: Rollout) -> dict[str, jax.Array]:
    """Table III metrics of one episode (batch with ``vmap``).

    success: every robot within goal_radius at some step; total_time: sum over robots of the
    steps to first reach (T if never); total_distance: sum over robots of the path length up to
    the first reach (the whole path if never); collisions: robot-pair-steps in collision;
    total_reward: summed over robots and steps; min_distance: smallest pairwise distance.
    """
    t = r.reached.shape[0]
    ever = r.reached.any(axis=0)  # [N]
    first = jnp.where(ever, jnp.argmax(r.reached, axis=0) + 1, t)  # [N] steps to first reach
    seg = jnp.linalg.norm(jnp.diff(r.pos, axis=0), axis=-1)  # [T, N]
    before = jnp.arange(1, t + 1)[:, None] <= first[None]  # [T, N]
    collisions = r.collision_pairs.sum()
    return {
        "success": ever.all().astype(jnp.float32),
        "reached_fraction": ever.mean(),
        "total_time": first.sum().astype(jnp.float32),
        "total_distance": jnp.sum(seg * before),
        "total_reward": r.reward.sum(),
        "collisions": collisions.astype(jnp.float32),
        "collision_episode": (collisions > 0).astype(jnp.float32),
        "min_distance": r.min_distance.min(),
    }


def eval_scenes(
    params: EnvParams, num: int, scenario: str = "random", key: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """``num`` held-out scenes ``[num, N, 2]`` (random scenes use the evaluation root key)."""
    key = jax.random.PRNGKey(EVAL_SEED) if key is None else key
    fn = scenarios.get(scenario)
    keys = jax.random.split(key, num)
    if scenario == "random":
        return jax.vmap(
            lambda k: fn(k, params.num_robots, params.arena_half_size, params.safe_distance)
        )(keys)
    starts, goals = fn()
    return jnp.broadcast_to(starts, (num,) + starts.shape), jnp.broadcast_to(
        goals, (num,) + goals.shape
    )


def evaluate(
    controller: Controller,
    params: EnvParams,
    num_scenarios: int = 100,
    scenario: str = "random",
    key: jax.Array | None = None,
    per_episode: bool = False,
) -> dict[str, jax.Array]:
    """Means of ``episode_metrics`` over ``num_scenarios`` held-out scenes (``per_episode`` keeps
    the ``[num_scenarios]`` arrays). Jit-compatible; the controller is closed over."""
    starts, goals = eval_scenes(params, num_scenarios, scenario, key)
    keys = jax.random.split(jax.random.PRNGKey(EVAL_SEED + 1), num_scenarios)
    rolls = jax.vmap(lambda s, g, k: rollout(controller, s, g, params, k))(starts, goals, keys)
    m = jax.vmap(episode_metrics)(rolls)
    if per_episode:
        return m
    out = {k: v.mean() for k, v in m.items()}
    out["collisions"] = m["collisions"].sum()
    out["min_distance"] = m["min_distance"].min()
    return out
