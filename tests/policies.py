"""Untrained policies for tests: actors with random weights in the default world's observation
and dynamics (so that no training is needed to exercise the planner and the evaluation)."""

from __future__ import annotations

import jax

from envs import EnvParams, obs_dim
from masac_jax.networks import Actors
from masac_jax.policy import DYNAMICS_FIELDS, OBS_FIELDS, Policy

FIELDS = {f: getattr(EnvParams(), f) for f in OBS_FIELDS + DYNAMICS_FIELDS}
"""The observation and dynamics fields of the default world."""


def random_policy(
    fields: dict = FIELDS, seed: int = 0, hidden: tuple[int, ...] = (32, 32), actors: int = 1
) -> Policy:
    """``actors`` tanh-Gaussian actors (one shared by default) with freshly initialized weights."""
    net = Actors("gaussian", hidden, actors)
    params = net.init(jax.random.PRNGKey(seed), obs_dim(EnvParams(num_robots=1, **fields)))
    return Policy(params, hidden, fields)
