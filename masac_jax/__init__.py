"""masac-jax: MASAC front-end, safety-zone minimal-snap back-end, and the hybrid planner.

The names below are imported from their modules on first use, so ``import masac_jax.config``
(or ``python -m experiments.train --help``) loads neither the planner nor the back-end ``qp``.
"""

from masac_jax._lazy import lazy_exports

_EXPORTS = {
    "PRESETS": "masac_jax.config",
    "HParams": "masac_jax.config",
    "TrainConfig": "masac_jax.config",
    "episode_metrics": "masac_jax.evaluate",
    "rollout": "masac_jax.evaluate",
    "load_frontend": "masac_jax.frontends",
    "HybridPlanner": "masac_jax.planner",
    "PlanResult": "masac_jax.planner",
    "Policy": "masac_jax.policy",
    "average_policies": "masac_jax.policy",
    "load_policy": "masac_jax.policy",
    "load_pretrained": "masac_jax.policy",
    "TrainState": "masac_jax.train",
    "make_train": "masac_jax.train",
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
