"""The learners the trainer drives, one module each, behind a small registry."""

from __future__ import annotations

import dataclasses
from collections.abc import Callable

from masac_jax.algos.common import Algorithm
from masac_jax.algos.ddpg import make_maddpg, make_matd3
from masac_jax.algos.maac import make_maac
from masac_jax.algos.masac import make_masac
from masac_jax.config import ALGORITHM_NAMES, TrainConfig

__all__ = ["ALGORITHMS", "LEARNER_DEFAULTS", "Algorithm", "learner_config", "make_algorithm"]

ALGORITHMS: dict[str, Callable[[TrainConfig], Algorithm]] = {
    "masac": make_masac,
    "maddpg": make_maddpg,
    "matd3": make_matd3,
    "maac": make_maac,
}
assert tuple(ALGORITHMS) == ALGORITHM_NAMES


LEARNER_DEFAULTS: dict[str, dict[str, object]] = {
    "maddpg": {"action_range": 1.0},
    "matd3": {"action_range": 1.0},
    "maac": {"critic": "attention", "action_range": 1.0},
}
"""TrainConfig fields a learner needs that the presets do not set (MAAC's attention critic; the
actions of Eq. (10) for every learner but MASAC, whose ``cpu`` preset widens them)."""


def learner_config(config: TrainConfig, name: str) -> TrainConfig:
    """``config`` for learner ``name`` with its ``LEARNER_DEFAULTS``; an unknown name lists the
    valid ones."""
    if name not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {name!r}; valid: {sorted(ALGORITHMS)}")
    return dataclasses.replace(config, algorithm=name, **LEARNER_DEFAULTS.get(name, {}))


def make_algorithm(config: TrainConfig) -> Algorithm:
    """The learner ``config.algorithm`` names (an unknown name lists the valid ones)."""
    if config.algorithm not in ALGORITHMS:
        raise ValueError(f"unknown algorithm {config.algorithm!r}; valid: {sorted(ALGORITHMS)}")
    return ALGORITHMS[config.algorithm](config)
