"""Front-ends of the hybrid planner: the named ones, the one adapter to a rollout controller, and
front-end waypoints.

A *front-end* is anything that acts in the world, one of:

- an object with ``controller(key, obs, state) -> action [N, 2]``: ``Policy`` (a learned actor,
  reading each robot's own observation), ``ScriptedPolicy``, ``ORCAController`` (reads the full
  state: perfect sensing);
- a callable ``obs [N, obs_dim] -> action [N, 2]``.

:func:`as_controller` turns any of them into the controller that ``masac_jax.evaluate.rollout``
runs, so the planner, the evaluation and the command-line tools share one rollout loop.
"""

from __future__ import annotations

import functools
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import EnvParams, EnvState
from masac_jax.config import ALGORITHM_NAMES

__all__ = [
    "FRONTENDS",
    "LEARNER_LABELS",
    "as_controller",
    "load_frontend",
    "policy_label",
    "rollout_waypoints",
]

Controller = Callable[[jax.Array, jax.Array, EnvState], jax.Array]

_SHIPPED = {"pretrained": "masac", **{n: n for n in ALGORITHM_NAMES if n != "masac"}}
"""Front-end name -> the learner whose shipped policy it is (``load_pretrained``)."""
FRONTENDS = (*_SHIPPED, "scripted", "orca", "orca_tuned")
"""Front-ends known by name (besides a ``Policy.save`` directory or a training run directory)."""

LEARNER_LABELS = {"masac": "MASAC", "maddpg": "MADDPG", "matd3": "MATD3", "maac": "MAAC"}
"""Display name of each learner (``masac_jax.config.ALGORITHM_NAMES``)."""


def policy_label(policy: Any, where: str) -> str:
    """``"MADDPG (where)"``: the learner that trained ``policy`` (its ``info``; MASAC when the
    policy does not say) and where it came from."""
    algo = (policy.info or {}).get("algorithm", "masac")
    return f"{LEARNER_LABELS.get(algo, algo)} ({where})"


def load_frontend(name: str | Path, params: EnvParams | None = None) -> tuple[Any, str]:
    """``(front-end, label)`` for a name of :data:`FRONTENDS` or a directory.

    ``pretrained``: the shipped MASAC policy; ``maddpg``, ``matd3``, ``maac``: that learner's
    shipped policy (``load_pretrained(name)``; ``FileNotFoundError`` saying how to make one when
    none is shipped); ``scripted``: ``ScriptedPolicy``; ``orca`` and
    ``orca_tuned``: ``ORCAController`` with RVO2's defaults or ``WORLD_TUNED``; a directory: a
    ``Policy.save`` directory (``policy.json``) or a training run directory (``config.json``; its
    best seed). ``params`` is the world the scripted and ORCA front-ends are built for (default:
    ``EnvParams()``). Raises ``ValueError`` for an unknown name, listing the valid ones.
    """
    params = EnvParams() if params is None else params
    key = str(name)
    if key in _SHIPPED:
        from masac_jax.policy import load_pretrained

        learner = _SHIPPED[key]
        return load_pretrained(learner), f"{LEARNER_LABELS[learner]} (shipped policy)"
    if key == "scripted":
        from masac_jax.baselines.scripted import ScriptedPolicy

        return ScriptedPolicy(params), "scripted goal seeking (own observations)"
    if key in ("orca", "orca_tuned"):
        from masac_jax.baselines.orca import WORLD_TUNED, ORCAController

        if key == "orca":
            return ORCAController(params), "ORCA (RVO2 defaults, perfect sensing)"
        return ORCAController(params, **WORLD_TUNED), "ORCA (WORLD_TUNED, perfect sensing)"
    path = Path(name)
    if (path / "policy.json").is_file():
        from masac_jax.policy import Policy

        pol = Policy.load(path)
        return pol, policy_label(pol, path.name)
    if (path / "config.json").is_file():
        from masac_jax.policy import load_policy

        pol = load_policy(path)
        return pol, policy_label(pol, f"{path.name}, seed {pol.info['seed']}")
    raise ValueError(
        f"unknown front-end {key!r}: give one of {list(FRONTENDS)}, a Policy.save directory "
        "(with policy.json) or a training run directory (with config.json)"
    )


def as_controller(frontend: Any, params: EnvParams) -> Controller:
    """The rollout controller ``(key, obs, state) -> action [N, 2]`` of any front-end in the world
    ``params`` (an ``ORCAController`` tracks its velocity with these ``params``)."""
    from masac_jax.baselines.orca import ORCAController

    if isinstance(frontend, ORCAController):
        return lambda key, obs, state: frontend(key, obs, state, params)
    if callable(getattr(frontend, "controller", None)):
        return frontend.controller
    if callable(frontend):
        return lambda key, obs, state: frontend(obs)
    raise TypeError(
        "frontend must be a Policy, a ScriptedPolicy, an ORCAController, an object with "
        "controller(key, obs, state), or a callable mapping observations to actions; got "
        f"{type(frontend).__name__}"
    )


@functools.lru_cache(maxsize=8)
def _scripted(params: EnvParams) -> Any:
    from masac_jax.baselines.scripted import ScriptedPolicy

    return ScriptedPolicy(params)


@functools.lru_cache(maxsize=16)
def _waypoint_program(controller: Controller, params: EnvParams, steps: int) -> Callable:
    from masac_jax.evaluate import rollout

    def one(start, goal, key):
        return jnp.swapaxes(rollout(controller, start, goal, params, key, steps).pos, 0, 1)

    return jax.jit(jax.vmap(one))


def rollout_waypoints(
    starts: Any,
    goals: Any,
    params: EnvParams | None = None,
    frontend: Any = None,
    steps: int | None = None,
    key: jax.Array | None = None,
) -> np.ndarray:
    """Raw front-end waypoints: the positions of one rollout, ``[..., N, steps + 1, 2]``.

    ``starts``/``goals``: ``[N, 2]`` or a batch ``[B, N, 2]``; ``params``: the world (default
    ``EnvParams(num_robots=N)``); ``frontend``: any front-end (default: ``ScriptedPolicy``);
    ``steps``: default ``params.episode_length``. One waypoint per world step, the start first.
    The planner's waypoints additionally glide onto the goal once reached
    (``masac_jax.planner.hold_at_goal``).
    """
    s = jnp.asarray(starts, jnp.float32)
    g = jnp.asarray(goals, jnp.float32)
    single = s.ndim == 2
    s, g = (s[None], g[None]) if single else (s, g)
    params = EnvParams(num_robots=int(s.shape[1])) if params is None else params
    frontend = _scripted(params) if frontend is None else frontend
    steps = int(params.episode_length) if steps is None else int(steps)
    key = jax.random.PRNGKey(0) if key is None else key
    program = _waypoint_program(as_controller(frontend, params), params, steps)
    wp = np.asarray(program(s, g, jax.random.split(key, s.shape[0])))
    return wp[0] if single else wp
