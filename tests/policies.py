"""Untrained policies for tests: a few actors with random weights and the observation options of
the shipped policy (so that no training is needed to exercise the planner and the evaluation)."""

from __future__ import annotations

import jax
import jax.numpy as jnp

from envs import EnvParams, obs_dim
from masac_jax.networks import Actor
from masac_jax.policy import Policy

OBS = {
    "num_neighbors": 2,
    "index_slots": 3,
    "observe_neighbor_velocity": True,
    "sensing_radius": float("inf"),
    "safe_distance": 0.3,
}
"""The observation options of the shipped policy."""


def random_policy(
    obs_params: dict = OBS, seed: int = 0, hidden: tuple[int, ...] = (32, 32)
) -> Policy:
    """Three actors with freshly initialized weights."""
    actor = Actor(hidden)
    keys = jax.random.split(jax.random.PRNGKey(seed), 3)
    dim = obs_dim(EnvParams(num_robots=1, **obs_params))
    params = jax.vmap(actor.init, (0, None))(keys, jnp.zeros(dim))
    return Policy(params, hidden, obs_params)
