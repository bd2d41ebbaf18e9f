"""masac-jax: MASAC front-end, safety-zone minimal-snap back-end, and the hybrid planner."""

from masac_jax.config import PRESETS, HParams, TrainConfig
from masac_jax.evaluate import episode_metrics, evaluate, rollout
from masac_jax.planner import HybridPlanner, PlanResult
from masac_jax.policy import Policy, load_policy, load_pretrained
from masac_jax.train import TrainState, make_train

__all__ = [
    "PRESETS",
    "HParams",
    "HybridPlanner",
    "PlanResult",
    "Policy",
    "TrainConfig",
    "TrainState",
    "episode_metrics",
    "evaluate",
    "load_policy",
    "load_pretrained",
    "make_train",
    "rollout",
]
