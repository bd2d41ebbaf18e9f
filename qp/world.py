"""The robots' world as the back-end sees it: dynamics, speed cap, arena and safe distance.

``WorldModel.from_env(envs.EnvParams(...))`` copies the fields of the world that decide whether a
plan can be driven and whether it keeps the robots apart. The world moves each robot by

    v' = (1 - damping) v + a dt,   |a_x|, |a_y| <= max_accel,   |v'| <= max_speed,   p' = p + v' dt,

positions clipped to ``[-arena_half_size, arena_half_size]^2``. In continuous time this is
``dv/dt = a - (damping / dt) v``, so a trajectory needs the action ``acc + (damping / dt) vel`` per
axis. Frozen and hashable: it is part of the jit cache key of ``qp.smooth``.
"""

from __future__ import annotations

import dataclasses
import math
from typing import Any

import jax

__all__ = ["WorldModel"]


@dataclasses.dataclass(frozen=True)
class WorldModel:
    """The world fields the back-end plans for (``envs.EnvParams`` names and meanings)."""

    dt: float = 0.1
    """Seconds per world step (``EnvParams.dt``)."""
    damping: float = 0.25
    """Velocity damping per step, in [0, 1) (``EnvParams.damping``)."""
    max_accel: float = 1.0
    """Per-axis action bound times the acceleration scale, m/s^2 (``EnvParams.max_accel``)."""
    max_speed: float = 1.0
    """Cap on the speed ``|v|`` after each step, m/s (``EnvParams.max_speed``)."""
    arena_half_size: float = 1.0
    """Positions are clipped to ``[-h, h]^2``, m (``EnvParams.arena_half_size``)."""
    safe_distance: float = 0.3
    """Two robots collide when their centres are closer than this, m
    (``EnvParams.safe_distance``)."""

    @classmethod
    def from_env(cls, params: Any) -> WorldModel:
        """From an ``envs.EnvParams`` (or a ``WorldModel``); every field must be concrete.

        Raises ``TypeError`` for other types and ``ValueError`` naming a traced or out-of-range
        field.
        """
        if isinstance(params, WorldModel):
            return params.validate()
        from envs import EnvParams

        if not isinstance(params, EnvParams):
            raise TypeError(f"world must be an envs.EnvParams, got {type(params).__name__}")
        values = {}
        for f in dataclasses.fields(cls):
            v = getattr(params, f.name)
            if isinstance(v, jax.core.Tracer):
                raise ValueError(f"world.{f.name} must be concrete (not traced) for qp.smooth")
            values[f.name] = float(v)
        return cls(**values).validate()

    def validate(self) -> WorldModel:
        """Raises ``ValueError`` naming the first out-of-range field; returns ``self``."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if not isinstance(v, int | float) or not math.isfinite(v):
                raise ValueError(f"world.{f.name} must be a finite number, got {v!r}")
        for name in ("dt", "max_accel", "max_speed", "arena_half_size", "safe_distance"):
            if getattr(self, name) <= 0:
                raise ValueError(f"world.{name} must be > 0, got {getattr(self, name)!r}")
        if not 0 <= self.damping < 1:
            raise ValueError(f"world.damping must be in [0, 1), got {self.damping!r}")
        return self

    @property
    def damping_rate(self) -> float:
        """``c / dt`` (1/s): the continuous-time velocity decay rate."""
        return self.damping / self.dt
