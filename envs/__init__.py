"""Pure-JAX vectorized multi-robot world (Section II-B of the paper)."""

from envs import scenarios
from envs.world import (
    EnvParams,
    EnvState,
    MultiRobotEnv,
    obs_dim,
    obs_layout,
    validate_params,
    validate_scene,
)

__all__ = [
    "EnvParams",
    "EnvState",
    "MultiRobotEnv",
    "obs_dim",
    "obs_layout",
    "scenarios",
    "validate_params",
    "validate_scene",
]
