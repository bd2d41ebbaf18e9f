"""ORCA in the project's double-integrator world: the adapter around the RVO2 port.

:mod:`masac_jax.baselines.rvo2` computes ORCA velocities for holonomic robots; here the ORCA
velocity is tracked in ``envs``' world by an acceleration command inside the action bounds, so
:class:`ORCAController` is a drop-in for a learned front-end: ``controller(key, obs, state)``
reads the full world state (perfect sensing) and ignores the observation. Roll it out with
``masac_jax.evaluate.rollout`` like any other controller.

The mirror-symmetric ``crossing`` scene stalls without symmetry breaking (the reciprocal rule keeps
robots 0 and 1 mirrored); :data:`WORLD_TUNED` includes a small right-hand lean that resolves it.
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp

from envs import EnvParams, EnvState
from masac_jax.baselines.rvo2 import ORCAConfig, orca_velocities, preferred_velocity

__all__ = ["WORLD_TUNED", "ORCAController", "world_action", "world_config"]


def _concrete_float(params: EnvParams, name: str) -> float:
    value = getattr(params, name)
    if isinstance(value, jax.core.Tracer):
        raise TypeError(f"world_config needs concrete EnvParams; EnvParams.{name} is traced")
    return float(value)


WORLD_TUNED: dict[str, float] = {
    "margin": 0.02,
    "time_horizon": 1.0,
    "goal_gain": 2.0,
    "symmetry_breaking": 0.01,
}
"""Keyword settings for :func:`world_config` / :class:`ORCAController` that work better in the
double-integrator world than the plain defaults: a 2 cm radius margin absorbs the tracking lag
(no pair closer than ``safe_distance`` in 300 steps of crossing, one_sided(6) or bilateral(12),
nor in 150 steps of 100 random 3-robot scenes; the defaults give 3, 36, 16 and 1 such pair-steps),
a 1 s horizon and goal gain 2 arrive sooner, and the right-hand symmetry breaking resolves the
mirror-symmetric crossing scene (step 58 against 170). Use as
``ORCAController(params, **WORLD_TUNED)``. Chosen on random scenes from seed 2024."""


def world_config(params: EnvParams, margin: float = 0.0, **overrides: Any) -> ORCAConfig:
    """ORCA parameters for the project's world: ``radius = safe_distance / 2 + margin``,
    ``max_speed`` the speed the world reaches under full acceleration along an axis,
    ``max_accel dt / damping`` (capped by ``EnvParams.max_speed``), ``time_step = dt``.
    Any :class:`ORCAConfig` field can be overridden by keyword."""
    safe = _concrete_float(params, "safe_distance")
    dt = _concrete_float(params, "dt")
    damping = _concrete_float(params, "damping")
    reach = _concrete_float(params, "max_accel") * dt / damping if damping > 0 else math.inf
    margin = float(margin)
    if not math.isfinite(margin):
        raise ValueError(f"world_config: margin must be finite, got {margin!r}")
    if safe / 2 + margin <= 0:
        raise ValueError(
            f"world_config: radius = safe_distance / 2 + margin = {safe / 2 + margin!r} must be "
            f"> 0 (margin must be > {-safe / 2!r})"
        )
    fields = dict(
        radius=safe / 2 + margin,
        max_speed=min(_concrete_float(params, "max_speed"), reach),
        time_step=dt,
    )
    fields.update(overrides)
    return ORCAConfig(**fields)


def world_action(
    state: EnvState, params: EnvParams, config: ORCAConfig, key: jax.Array | None = None
) -> jax.Array:
    """The action ``[N, 2]`` in ``[-1, 1]`` that tracks the ORCA velocity in the world:
    ``clip((v_orca - (1 - damping) v) / (dt max_accel), -1, 1)`` per axis."""
    pref = preferred_velocity(state.pos, state.goal, config, key)
    v_orca = orca_velocities(state.pos, state.vel, pref, config)
    a = (v_orca - (1.0 - params.damping) * state.vel) / (params.dt * params.max_accel)
    return jnp.clip(a, -1.0, 1.0)


class ORCAController:
    """Perfect-sensing ORCA as a drop-in for a learned front-end in the world.

    ``controller(key, obs, state) -> action [n_robots, 2]`` (unbatched; vmap for a batch):
    ``obs`` is ignored, the full ``state`` is read. The ORCA parameters come from
    :func:`world_config` on the ``params`` given here (``margin`` and keyword overrides are
    passed on) unless ``config`` is given. ``controller`` tracks the ORCA velocity with these
    ``params``; calling the object, ``ctrl(key, obs, state, params)``, tracks it in another world
    with the same ORCA parameters. The key is used only by ``symmetry_mode="random"``.
    """

    def __init__(
        self,
        params: EnvParams,
        config: ORCAConfig | None = None,
        margin: float = 0.0,
        **overrides: Any,
    ):
        if config is not None and (overrides or margin):
            raise ValueError("ORCAController: pass either config or margin/overrides, not both")
        self.params = params
        self.config = config if config is not None else world_config(params, margin, **overrides)

    def __call__(
        self, key: jax.Array, obs: jax.Array, state: EnvState, params: EnvParams
    ) -> jax.Array:
        del obs
        return world_action(state, params, self.config, key)

    def controller(self, key: jax.Array, obs: jax.Array, state: EnvState) -> jax.Array:
        """The rollout controller in the world of the construction ``params``."""
        return self(key, obs, state, self.params)

    def __repr__(self) -> str:
        return f"ORCAController({self.config})"
