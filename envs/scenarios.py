"""Scenarios: pure functions of a key returning ``(starts, goals)``, each ``[n_robots, 2]``.

``random`` is the paper's training and 100-scenario evaluation distribution; ``crossing`` is its
3-robot fully interactive scene (Fig. 6); ``one_sided`` and ``bilateral`` are the 6- and 12-robot
generalization scenes (Fig. 7); ``circle_swap`` is the classical antipodal swap. The paper gives no
coordinates for its fixed scenes; the ones here are chosen so that straight-line paths cross,
and are documented on each function. Every function accepts a key (ignored unless the scene is
random or jittered) so the set is uniform.
"""

from __future__ import annotations

import math
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

__all__ = [
    "SCENARIOS",
    "bilateral",
    "circle_swap",
    "crossing",
    "get",
    "one_sided",
    "random",
    "scenario_arena",
]


def _place_apart(
    key: jax.Array, num: int, half: float, min_sep: float, max_tries: int
) -> jax.Array:
    """Places ``num`` points uniformly in ``[-half, half]^2``, pairwise at least ``min_sep`` apart.

    Sequential rejection sampling with ``max_tries`` candidates per point drawn in one call
    (static shapes, no while-loop); the first candidate that clears every placed point is taken.
    If none does (only possible in very crowded arenas), the one farthest from them is taken.
    """
    cand = jax.random.uniform(key, (num, max_tries, 2), minval=-half, maxval=half)
    placed = [cand[0, 0]]
    for i in range(1, num):
        prev = jnp.stack(placed)  # [i, 2]
        d = jnp.linalg.norm(cand[i][:, None, :] - prev[None], axis=-1)  # [tries, i]
        dmin = d.min(axis=1)
        ok = dmin >= min_sep
        idx = jnp.where(ok.any(), jnp.argmax(ok), jnp.argmax(dmin))
        placed.append(cand[i, idx])
    return jnp.stack(placed)


def random(
    key: jax.Array,
    num_robots: int = 3,
    arena_half_size: float = 1.0,
    min_separation: float = 0.3,
    max_tries: int | None = None,
) -> tuple[jax.Array, jax.Array]:
    """Starts and goals uniform in the arena; starts pairwise >= ``min_separation``, goals too.

    ``max_tries`` candidates per robot (default ``16 + 4 * num_robots``).
    """
    if max_tries is None:
        max_tries = 16 + 4 * num_robots
    ks, kg = jax.random.split(key)
    starts = _place_apart(ks, num_robots, arena_half_size, min_separation, max_tries)
    goals = _place_apart(kg, num_robots, arena_half_size, min_separation, max_tries)
    return starts, goals


def _jittered(
    key: jax.Array | None, starts: jax.Array, goals: jax.Array, jitter: float
) -> tuple[jax.Array, jax.Array]:
    """Adds independent uniform noise in ``[-jitter, jitter]`` to starts and goals (if asked)."""
    if key is None or not jitter:
        return starts, goals
    ks, kg = jax.random.split(key)
    noise = lambda k, x: x + jax.random.uniform(k, x.shape, minval=-jitter, maxval=jitter)
    return noise(ks, starts), noise(kg, goals)


def crossing(key: jax.Array | None = None, jitter: float = 0.0) -> tuple[jax.Array, jax.Array]:
    """The 3-robot fully interactive scene: three straight paths that all cross at the centre.

    Robot 0 goes lower-left to upper-right, robot 1 lower-right to upper-left, robot 2 top to
    bottom; straight at full speed they would all meet at the origin at about the same time.
    ``jitter`` adds uniform noise (in metres) to starts and goals.
    """
    starts = jnp.array([[-0.7, -0.5], [0.7, -0.5], [0.0, 0.75]])
    goals = jnp.array([[0.7, 0.5], [-0.7, 0.5], [0.0, -0.75]])
    return _jittered(key, starts, goals, jitter)


def one_sided(
    key: jax.Array | None = None, num_robots: int = 6, jitter: float = 0.0
) -> tuple[jax.Array, jax.Array]:
    """Robots start in a column on the left (x = -0.8) and cross to the right (x = 0.8).

    Goals are in the reversed vertical order, so every pair of paths crosses (the paper's
    "all robots interact fully from the same side to the other side"). Column spacing is 0.32 m.
    """
    ys = (jnp.arange(num_robots) - (num_robots - 1) / 2) * 0.32
    starts = jnp.stack([jnp.full(num_robots, -0.8), ys], axis=1)
    goals = jnp.stack([jnp.full(num_robots, 0.8), ys[::-1]], axis=1)
    return _jittered(key, starts, goals, jitter)


def bilateral(
    key: jax.Array | None = None, num_robots: int = 12, jitter: float = 0.0
) -> tuple[jax.Array, jax.Array]:
    """Two groups in a small arena (half-size 0.8) cross in opposite directions, lane by lane.

    Half the robots stand in two columns on the left (x = -0.7, -0.35), half mirrored on the
    right; every robot's goal is its mirror image in x, so each lane holds two head-on pairs.
    Needs an even ``num_robots`` >= 4; rows are spaced 0.4 m.
    """
    if num_robots < 4 or num_robots % 2:
        raise ValueError(f"bilateral: num_robots must be even and >= 4, got {num_robots}")
    per_side = num_robots // 2
    rows = math.ceil(per_side / 2)
    ys = (np.arange(rows) - (rows - 1) / 2) * 0.4
    left = jnp.array([[x, float(y)] for y in ys for x in (-0.7, -0.35)][:per_side])
    right = left * jnp.array([-1.0, 1.0])
    starts = jnp.concatenate([left, right], axis=0)
    goals = starts * jnp.array([-1.0, 1.0])
    return _jittered(key, starts, goals, jitter)


def circle_swap(
    key: jax.Array | None = None, num_robots: int = 4, radius: float = 0.8, jitter: float = 0.0
) -> tuple[jax.Array, jax.Array]:
    """Robots evenly spaced on a circle swap to the antipodal point (symmetric at 0 jitter)."""
    ang = 2 * jnp.pi * jnp.arange(num_robots) / num_robots
    starts = radius * jnp.stack([jnp.cos(ang), jnp.sin(ang)], axis=1)
    goals = -starts
    return _jittered(key, starts, goals, jitter)


SCENARIOS: dict[str, Callable[..., tuple[jax.Array, jax.Array]]] = {
    "random": random,
    "crossing": crossing,
    "one_sided": one_sided,
    "bilateral": bilateral,
    "circle_swap": circle_swap,
}

# Team size and arena half-size each fixed scene is designed for.
_DEFAULTS: dict[str, tuple[int, float]] = {
    "random": (3, 1.0),
    "crossing": (3, 1.0),
    "one_sided": (6, 1.0),
    "bilateral": (12, 0.8),
    "circle_swap": (4, 1.0),
}


def get(name: str) -> Callable[..., tuple[jax.Array, jax.Array]]:
    """Looks up a scenario by name; an unknown name lists the valid ones."""
    if name not in SCENARIOS:
        raise ValueError(f"unknown scenario {name!r}; valid: {sorted(SCENARIOS)}")
    return SCENARIOS[name]


def scenario_arena(name: str) -> tuple[int, float]:
    """``(default num_robots, arena_half_size)`` for a scenario name."""
    get(name)
    return _DEFAULTS[name]
