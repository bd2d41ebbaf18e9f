"""A hand-written decentralized policy: goal seeking with short-range repulsion.

It reads only a robot's own observation (Eq. (11)), so it is a drop-in front-end wherever a
learned policy goes (``controller(key, obs, state)``, like ``Policy.controller``). It is a
reference for tests, demos and the back-end, not a competitive planner.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import EnvParams, EnvState, obs_layout

__all__ = ["ScriptedPolicy"]


class ScriptedPolicy:
    """``act(obs, key=None)``: ``[..., n_robots, obs_dim]`` -> ``[..., n_robots, 2]`` in [-1, 1].

    Velocity tracking (the world's velocity update inverted) of ``cruise_speed`` towards the goal
    (slowing inside ``slow_radius``), plus a repulsive velocity away from every visible neighbour
    closer than ``repulse_radius``, with a sideways component (each robot turns right) so that
    head-on pairs do not deadlock.
    """

    def __init__(
        self,
        params: EnvParams,
        cruise_speed: float = 0.45,
        slow_radius: float = 0.3,
        repulse_radius: float = 0.55,
        repulse_gain: float = 0.6,
    ):
        self.params = params
        self.layout = obs_layout(params)
        self.cruise_speed = cruise_speed
        self.slow_radius = slow_radius
        self.repulse_radius = repulse_radius
        self.repulse_gain = repulse_gain

    def act(self, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        del key
        lay = self.layout
        vel = obs[..., lay["vel"]]
        goal = obs[..., lay["goal_rel"]]
        dist = jnp.linalg.norm(goal, axis=-1, keepdims=True)
        speed = self.cruise_speed * jnp.minimum(1.0, dist / self.slow_radius)
        v_des = goal / jnp.maximum(dist, 1e-6) * speed
        k = self.params.num_neighbors
        if k:
            slots = obs[..., lay["neighbors"]].reshape(obs.shape[:-1] + (k, -1))
            rel, mask = slots[..., :2], slots[..., -1:]
            d = jnp.linalg.norm(rel, axis=-1, keepdims=True)
            w = mask * jnp.clip((self.repulse_radius - d) / self.repulse_radius, 0.0, 1.0)
            away = -rel / jnp.maximum(d, 1e-6)
            right = jnp.stack([away[..., 1], -away[..., 0]], axis=-1)
            v_des = v_des + self.repulse_gain * jnp.sum(w * (away + 0.7 * right), axis=-2)
        p = self.params
        accel = (v_des - (1.0 - p.damping) * vel) / (p.dt * p.max_accel)
        return jnp.clip(accel, -1.0, 1.0)

    def controller(self, key: jax.Array, obs: jax.Array, state: EnvState) -> jax.Array:
        """Rollout controller: the action from each robot's own observation."""
        del state
        return self.act(obs, key)
