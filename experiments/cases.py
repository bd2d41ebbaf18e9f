"""Evaluation cases: a scene set in a world (team size, arena, episode length) and its scenes.

A ``Case`` is data, so the evaluation runs any list of them: the random scenes of Table III for
any team size, the fixed scenes of Fig. 6 and Fig. 7, with one or many jittered episodes. Only
this module knows how a scene set is drawn and which arena it is designed for.
"""

from __future__ import annotations

import dataclasses
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import EnvParams, scenarios, validate_params, validate_scene

__all__ = ["FIXED_SCENES", "Case", "draw_scene", "env_overrides", "make_case", "scene_batch"]

FIXED_SCENES = ("crossing", "one_sided", "bilateral", "circle_swap")
"""The scene sets with fixed coordinates (``random`` is Table III's distribution)."""
_FIXED_TEAM = {"crossing": 3}
"""Scene sets defined for one team size only."""


@dataclasses.dataclass(frozen=True)
class Case:
    """One evaluation case: ``episodes`` scenes of ``scene_set`` in the world ``params``."""

    scene_set: str
    """A name of ``envs.scenarios.SCENARIOS``."""
    params: EnvParams
    """The world every method runs in (team size ``params.num_robots``, arena, episode length,
    and the observation options of the learned policy)."""
    episodes: int = 1
    """Scenes: random ones from the evaluation key, or copies of a fixed scene (jittered when
    ``jitter > 0``)."""
    jitter: float = 0.0
    """Uniform noise in metres on the starts and goals of a fixed scene (0: the scene itself)."""

    def __post_init__(self) -> None:
        scenarios.get(self.scene_set)  # an unknown name lists the valid ones
        validate_params(self.params)
        if isinstance(self.episodes, bool) or not isinstance(self.episodes, int):
            raise TypeError(f"Case.episodes must be an int, got {self.episodes!r}")
        if self.episodes < 1:
            raise ValueError(f"Case.episodes must be >= 1, got {self.episodes}")
        if not (float(self.jitter) >= 0):
            raise ValueError(f"Case.jitter must be >= 0, got {self.jitter!r}")

    @property
    def num_robots(self) -> int:
        return int(self.params.num_robots)

    @property
    def name(self) -> str:
        """``scene_set-N-T``: scene set, team size and episode length."""
        return f"{self.scene_set}-{self.num_robots}-{int(self.params.episode_length)}"

    def describe(self) -> dict[str, Any]:
        """The case's settings as JSON data."""
        return {
            "scene_set": self.scene_set,
            "num_robots": self.num_robots,
            "arena_half_size": float(self.params.arena_half_size),
            "episode_length": int(self.params.episode_length),
            "episodes": self.episodes,
            "jitter": float(self.jitter),
        }


def env_overrides(params: EnvParams) -> dict[str, Any]:
    """Every ``EnvParams`` field but the team size, as keyword overrides (``HybridPlanner(env=)``,
    ``Policy.env_params``)."""
    return {
        f.name: getattr(params, f.name)
        for f in dataclasses.fields(EnvParams)
        if f.name != "num_robots"
    }


def make_case(
    scene_set: str,
    base: EnvParams,
    num_robots: int | None = None,
    episode_length: int | None = None,
    episodes: int = 1,
    jitter: float = 0.0,
) -> Case:
    """The case of ``scene_set`` in ``base``'s world (observation, dynamics, reward), in the arena
    the scene set is designed for: random scenes in ``masac_jax.evaluate.random_case``'s arena for
    the team size (2 m for 3 and 6 robots, 3 m for 12, the same density beyond), fixed scenes in
    ``envs.scenarios.scenario_arena``'s.

    ``num_robots``: default the scene set's own team size (3 for random); ``episode_length``:
    default the standard case's (``masac_jax.evaluate``). Raises ``ValueError`` for a team size a
    fixed-size scene set does not have.
    """
    from masac_jax.evaluate import case_params, fixed_case, random_case

    scenarios.get(scene_set)
    default_n = scenarios.scenario_arena(scene_set)[0]
    n = default_n if num_robots is None else int(num_robots)
    _check_team(scene_set, n)
    steps = 100 if episode_length is None else int(episode_length)
    std = random_case(n) if scene_set == "random" else fixed_case(scene_set, n, steps)
    params = case_params(std, base)
    if episode_length is not None:
        params = params.replace(episode_length=int(episode_length))
    return Case(scene_set, params, episodes, jitter)


def _check_team(scene_set: str, n: int) -> None:
    if scene_set in _FIXED_TEAM and n != _FIXED_TEAM[scene_set]:
        raise ValueError(
            f"scene set {scene_set!r} has {_FIXED_TEAM[scene_set]} robots, got {n} robots"
        )


def draw_scene(
    scene_set: str,
    key: jax.Array,
    num_robots: int,
    arena_half_size: float,
    safe_distance: float = 0.3,
    jitter: float = 0.0,
) -> tuple[jax.Array, jax.Array]:
    """One scene ``(starts, goals)``, each ``[num_robots, 2]``. Raises ``ValueError`` for a team
    size a fixed-size scene set does not have."""
    _check_team(scene_set, num_robots)
    fn = scenarios.get(scene_set)
    if scene_set == "random":
        return fn(key, num_robots, arena_half_size, safe_distance)
    if scene_set in _FIXED_TEAM:
        return fn(key, jitter=jitter)
    return fn(key, num_robots, jitter=jitter)


def scene_batch(case: Case) -> tuple[np.ndarray, np.ndarray]:
    """The case's scenes ``[episodes, N, 2]``: random ones from ``masac_jax.evaluate``'s held-out
    key (the scenes of ``masac_jax.evaluate.evaluate``), fixed ones as they are or jittered from
    their own key."""
    from masac_jax.evaluate import EVAL_SEED, eval_scenes

    p = case.params
    if case.scene_set == "random":
        s, g = eval_scenes(p, case.episodes)
        return np.asarray(s), np.asarray(g)
    keys = jax.random.split(jax.random.PRNGKey(EVAL_SEED + 4), case.episodes)
    half, safe = float(p.arena_half_size), float(p.safe_distance)
    if case.jitter > 0:
        draw = lambda k: draw_scene(case.scene_set, k, case.num_robots, half, safe, case.jitter)
        s, g = jax.vmap(draw)(keys)
    else:
        s0, g0 = draw_scene(case.scene_set, keys[0], case.num_robots, half, safe)
        s = jnp.broadcast_to(s0, (case.episodes, *s0.shape))
        g = jnp.broadcast_to(g0, (case.episodes, *g0.shape))
    s, g = np.asarray(s), np.asarray(g)
    for e in range(case.episodes if case.jitter > 0 else 1):
        try:
            validate_scene(s[e], g[e], p)
        except ValueError as err:
            raise ValueError(f"case {case.name}, episode {e}: {err}") from None
    return s, g
