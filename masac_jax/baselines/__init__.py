"""Baselines of the paper's comparison: ORCA (perfect sensing) and a scripted goal seeker.

- :mod:`masac_jax.baselines.rvo2`: the pure-JAX port of RVO2's ORCA for holonomic robots; it
  needs only JAX.
- :mod:`masac_jax.baselines.orca`: ORCA in the project's world (``ORCAController``,
  ``WORLD_TUNED``).
- :mod:`masac_jax.baselines.scripted`: ``ScriptedPolicy``, goal seeking with repulsion on each
  robot's own observation.

Names are imported on first use, so ``import masac_jax.baselines.rvo2`` does not load the world.
"""

from masac_jax._lazy import lazy_exports

_EXPORTS = {
    "ORCAConfig": "masac_jax.baselines.rvo2",
    "orca_velocities": "masac_jax.baselines.rvo2",
    "rollout_holonomic": "masac_jax.baselines.rvo2",
    "ORCAController": "masac_jax.baselines.orca",
    "WORLD_TUNED": "masac_jax.baselines.orca",
    "world_config": "masac_jax.baselines.orca",
    "ScriptedPolicy": "masac_jax.baselines.scripted",
}
__all__, __getattr__, __dir__ = lazy_exports(__name__, globals(), _EXPORTS)
