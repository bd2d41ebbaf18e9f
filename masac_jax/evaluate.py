"""Batched evaluation rollouts, the paper's Table III metrics, and the evaluation cases.

A *controller* is any ``controller(key, obs, state) -> action [N, 2]`` for one world (learned
policies read only ``obs``; ORCA reads the full ``state``: perfect sensing). Rollouts run a fixed
number of steps without auto-reset, ``vmap``-ed over scenes.

Scenes come in two disjoint sets drawn from their own root keys: *validation* scenes
(``VAL_SEED``) pick checkpoints, seeds and tuned settings; *test* scenes (``EVAL_SEED``) are the
ones results are reported on. Neither shares a key with training (``PRNGKey(seed + s)``).
"""

from __future__ import annotations

import dataclasses
import math
import zlib
from collections.abc import Callable
from functools import partial

import jax
import jax.numpy as jnp
from flax import struct

from envs import EnvParams, EnvState, MultiRobotEnv, scenarios

__all__ = [
    "CASES",
    "EVAL_SEED",
    "REFERENCE_DENSITY",
    "STALL_SPEED",
    "STALL_WINDOW",
    "VAL_SEED",
    "EvalCase",
    "Rollout",
    "case_params",
    "case_scenes",
    "episode_metrics",
    "eval_scenes",
    "evaluate",
    "evaluate_case",
    "failure_metrics",
    "fixed_case",
    "random_case",
    "rollout",
    "summarize",
]

Controller = Callable[[jax.Array, jax.Array, EnvState], jax.Array]

EVAL_SEED = 20_221_017
"""Root key of the test scenes (reported results)."""
VAL_SEED = 31_415_926
"""Root key of the validation scenes (checkpoint, seed and setting selection)."""


@dataclasses.dataclass(frozen=True)
class EvalCase:
    """One evaluation setting: a scene family, a team size, an arena and an episode length."""

    scenario: str
    """``envs.scenarios`` name: ``random`` (scenes drawn per key) or a fixed scene (jittered)."""
    num_robots: int
    """Team size."""
    arena_half_size: float
    """Arena half-size h (metres)."""
    episode_length: int
    """Steps per episode."""
    jitter: float = 0.0
    """Fixed scenes: uniform noise (metres) on every start and goal, drawn per episode."""

    @property
    def density(self) -> float:
        """Robots per m^2."""
        return self.num_robots / (2 * self.arena_half_size) ** 2


def _fixed(name: str, n: int, steps: int) -> EvalCase:
    return EvalCase(name, n, scenarios.scenario_arena(name, n)[1], steps, jitter=0.05)


_DENSE = math.sqrt(24 / (12 / 9)) / 2  # 24 robots at the density of 12 in the 3 m arena
CASES: dict[str, EvalCase] = {
    "random3": EvalCase("random", 3, 1.0, 50),
    "random6": EvalCase("random", 6, 1.0, 100),
    "random12": EvalCase("random", 12, 1.5, 100),
    "random24": EvalCase("random", 24, round(_DENSE, 4), 150),
    "random100": EvalCase("random", 100, round(math.sqrt(100 / (12 / 9)) / 2, 4), 300),
    "crossing": _fixed("crossing", 3, 50),
    "one_sided6": _fixed("one_sided", 6, 100),
    "bilateral12": _fixed("bilateral", 12, 100),
    "one_sided24": _fixed("one_sided", 24, 150),
    "bilateral24": _fixed("bilateral", 24, 150),
}
"""The standard cases: held-out random scenes by team size (2 m arena for 3 and 6 robots, 3 m for
12, the same density for 24 and 100) and the jittered fixed scenes of Fig. 6 and Fig. 7."""


REFERENCE_DENSITY = 12 / 9
"""Robots per m^2 of the 12-robot, 3 m case; other team sizes' random cases use it too."""


def random_case(num_robots: int) -> EvalCase:
    """The random case of a team size: the standard one (``CASES["randomN"]``) if there is one,
    else the arena holding the team at ``REFERENCE_DENSITY`` (at least the 2 m arena) with an
    episode length that grows with the arena (50 steps per 2 m of side, in tens)."""
    if f"random{num_robots}" in CASES:
        return CASES[f"random{num_robots}"]
    half = scenarios.density_arena(num_robots, REFERENCE_DENSITY)
    return EvalCase("random", num_robots, round(half, 4), int(10 * math.ceil(5 * half)))


def fixed_case(scenario: str, num_robots: int | None = None, steps: int = 100) -> EvalCase:
    """A fixed scene's case in its own arena (``scenarios.scenario_arena``), jittered by 0.05 m:
    the standard one if there is one (``CASES["one_sided6"]``...), else ``steps`` long."""
    n = scenarios.scenario_arena(scenario, num_robots)[0]
    name = scenario if scenario == "crossing" else f"{scenario}{n}"
    return CASES[name] if name in CASES else _fixed(scenario, n, steps)


def case_params(case: EvalCase, base: EnvParams) -> EnvParams:
    """``base`` (observation, dynamics, reward) with the case's team, arena and episode length,
    no padding and no density range."""
    return base.replace(
        num_robots=case.num_robots,
        min_team_size=0,
        density_min=0.0,
        density_max=0.0,
        arena_half_size=case.arena_half_size,
        episode_length=case.episode_length,
    )


def _case_key(name: str, split: str) -> jax.Array:
    if split not in ("test", "val"):
        raise ValueError(f"split must be 'test' or 'val', got {split!r}")
    root = EVAL_SEED if split == "test" else VAL_SEED
    return jax.random.fold_in(jax.random.PRNGKey(root), zlib.crc32(name.encode()) % (2**31))


def case_scenes(
    case: EvalCase, num: int, key: jax.Array, safe_distance: float = 0.3
) -> tuple[jax.Array, jax.Array]:
    """``num`` scenes ``[num, n, 2]`` of a case drawn from ``key``: one compiled program per
    scenario, team, count and jitter (the same numbers as drawing them un-jitted, measured
    bit-identical on the test and validation cases)."""
    return _scenes(
        key,
        case.arena_half_size,
        safe_distance,
        scenario=case.scenario,
        num_robots=case.num_robots,
        num=num,
        jitter=case.jitter,
    )


@partial(jax.jit, static_argnames=("scenario", "num_robots", "num", "jitter"))
def _scenes(
    key: jax.Array,
    arena_half_size: jax.Array,
    safe_distance: jax.Array,
    *,
    scenario: str,
    num_robots: int,
    num: int,
    jitter: float,
) -> tuple[jax.Array, jax.Array]:
    keys = jax.random.split(key, num)
    fn = scenarios.get(scenario)
    if scenario == "random":
        return jax.vmap(lambda k: fn(k, num_robots, arena_half_size, safe_distance))(keys)
    if scenario == "crossing":
        return jax.vmap(lambda k: fn(k, jitter=jitter))(keys)
    return jax.vmap(lambda k: fn(k, num_robots, jitter=jitter))(keys)


@struct.dataclass
class Rollout:
    pos: jax.Array  # [T+1, N, 2] positions, start included
    vel: jax.Array  # [T+1, N, 2]
    goal: jax.Array  # [N, 2]
    active: jax.Array  # [N] bool, the slots holding the team
    action: jax.Array  # [T, N, 2]
    reward: jax.Array  # [T, N]
    reached: jax.Array  # [T, N] within goal_radius after step t
    collision_pairs: jax.Array  # [T] pairs closer than safe_distance after step t
    min_distance: jax.Array  # [T] smallest pairwise distance after step t


def rollout(
    controller: Controller,
    starts: jax.Array,
    goals: jax.Array,
    params: EnvParams,
    key: jax.Array,
    num_steps: int | None = None,
    active: jax.Array | None = None,
    arena: float | jax.Array | None = None,
) -> Rollout:
    """One episode of ``num_steps`` (default ``episode_length``) steps from a given scene
    ``[N, 2]`` (``active`` ``[N]``: the slots in play, default all; ``arena``: default
    ``params.arena_half_size``)."""
    env = MultiRobotEnv()
    obs, state = env.init_state(starts, goals, params, active, arena)
    steps = params.episode_length if num_steps is None else num_steps

    def body(carry, k):
        obs, state = carry
        ka, ks = jax.random.split(k)
        action = controller(ka, obs, state)
        obs, new, reward, _, _, info = env.step_env(ks, state, action, params)
        out = (
            new.pos,
            new.vel,
            action,
            reward,
            info["reached"],
            info["collision_pairs"],
            info["min_distance"],
        )
        return (obs, new), out

    _, (pos, vel, act, rew, reached, pairs, mind) = jax.lax.scan(
        body, (obs, state), jax.random.split(key, steps)
    )
    return Rollout(
        pos=jnp.concatenate([state.pos[None], pos]),
        vel=jnp.concatenate([state.vel[None], vel]),
        goal=state.goal,
        active=state.active,
        action=act,
        reward=rew,
        reached=reached,
        collision_pairs=pairs,
        min_distance=mind,
    )


def episode_metrics(r: Rollout) -> dict[str, jax.Array]:
    """Table III metrics of one episode over its active robots (batch with ``vmap``).

    success: every robot within goal_radius at some step; reached_fraction: the share of robots
    that did; total_time: sum over robots of the steps to first reach (T if never);
    total_distance: sum over robots of the path length up to the first reach (the whole path if
    never); straight_distance: sum of the start-goal distances; collisions: robot-pair-steps in
    collision; collision_episode: 1 if any; total_reward: summed over robots and steps;
    min_distance: smallest pairwise distance.
    """
    t = r.reached.shape[0]
    act = r.active
    ever = r.reached.any(axis=0) | ~act  # [N]
    first = jnp.where(ever, jnp.argmax(r.reached, axis=0) + 1, t)  # [N] steps to first reach
    first = jnp.where(act, first, 0)
    seg = jnp.linalg.norm(jnp.diff(r.pos, axis=0), axis=-1)  # [T, N]
    before = (jnp.arange(1, t + 1)[:, None] <= first[None]) & act[None]  # [T, N]
    collisions = r.collision_pairs.sum()
    straight = jnp.linalg.norm(r.goal - r.pos[0], axis=-1)
    return {
        "success": ever.all().astype(jnp.float32),
        "reached_fraction": jnp.sum(ever & act) / jnp.maximum(act.sum(), 1),
        "total_time": first.sum().astype(jnp.float32),
        "total_distance": jnp.sum(seg * before),
        "straight_distance": jnp.sum(jnp.where(act, straight, 0.0)),
        "total_reward": jnp.sum(jnp.where(act[None], r.reward, 0.0)),
        "collisions": collisions.astype(jnp.float32),
        "collision_episode": (collisions > 0).astype(jnp.float32),
        "min_distance": r.min_distance.min(),
    }


STALL_SPEED = 0.05
"""Mean speed (m/s) over an episode's last ``STALL_WINDOW`` steps below which a robot that never
reached its goal counts as stalled rather than out of time."""
STALL_WINDOW = 10
"""Steps at the end of an episode over which ``failure_metrics`` averages the speed."""


def failure_metrics(r: Rollout) -> dict[str, jax.Array]:
    """Why robots fail, per episode (batch with ``vmap``), over the active robots that never came
    within goal_radius: ``stalled``, the share of the active robots that ended stalled (mean speed
    over the last ``STALL_WINDOW`` steps below ``STALL_SPEED``: a deadlock, or a yield that never
    resolved); ``moving``, the share still moving at the end (out of time); ``distance_left``, the
    sum over the failed robots of their final distance to the goal; ``failed``, their count."""
    failed = ~r.reached.any(axis=0) & r.active  # [N]
    speed = jnp.linalg.norm(r.vel[-STALL_WINDOW:], axis=-1).mean(axis=0)  # [N]
    stalled = failed & (speed < STALL_SPEED)
    n = jnp.maximum(r.active.sum(), 1)
    left = jnp.linalg.norm(r.goal - r.pos[-1], axis=-1)
    return {
        "stalled": stalled.sum() / n,
        "moving": (failed & ~stalled).sum() / n,
        "distance_left": jnp.sum(jnp.where(failed, left, 0.0)),
        "failed": failed.sum().astype(jnp.float32),
    }


def summarize(m: dict[str, jax.Array]) -> dict[str, jax.Array]:
    """Per-episode metrics ``[E]`` -> the episode means (collisions: the total over episodes;
    min_distance: the smallest)."""
    out = {k: v.mean() for k, v in m.items()}
    out["collisions"] = m["collisions"].sum()
    out["min_distance"] = m["min_distance"].min()
    return out


def eval_scenes(
    params: EnvParams, num: int, scenario: str = "random", key: jax.Array | None = None
) -> tuple[jax.Array, jax.Array]:
    """``num`` scenes ``[num, N, 2]`` for ``params`` (default key: the test root)."""
    key = jax.random.PRNGKey(EVAL_SEED) if key is None else key
    if scenario == "random":
        case = EvalCase("random", params.num_robots, params.arena_half_size, 1)
        return case_scenes(case, num, key, params.safe_distance)
    fn = scenarios.get(scenario)
    starts, goals = fn() if scenario == "crossing" else fn(None, params.num_robots)
    return jnp.broadcast_to(starts, (num,) + starts.shape), jnp.broadcast_to(
        goals, (num,) + goals.shape
    )


def _run(controller, starts, goals, params, key, per_episode, metrics=episode_metrics):
    keys = jax.random.split(key, starts.shape[0])
    rolls = jax.vmap(lambda s, g, k: rollout(controller, s, g, params, k))(starts, goals, keys)
    m = jax.vmap(metrics)(rolls)
    return m if per_episode else summarize(m)


def evaluate(
    controller: Controller,
    params: EnvParams,
    num_scenarios: int = 100,
    scenario: str = "random",
    key: jax.Array | None = None,
    per_episode: bool = False,
) -> dict[str, jax.Array]:
    """Means of ``episode_metrics`` over ``num_scenarios`` scenes of ``params``' team and arena
    (``per_episode`` keeps the ``[num_scenarios]`` arrays). Jit-compatible; the controller is
    closed over. Default scenes: the test root key."""
    starts, goals = eval_scenes(params, num_scenarios, scenario, key)
    return _run(controller, starts, goals, params, jax.random.PRNGKey(EVAL_SEED + 1), per_episode)


def evaluate_case(
    controller: Controller,
    case: EvalCase | str,
    base: EnvParams,
    num_scenarios: int,
    split: str = "test",
    per_episode: bool = False,
    metrics: Callable[[Rollout], dict[str, jax.Array]] = episode_metrics,
) -> dict[str, jax.Array]:
    """``evaluate`` on a case (``CASES`` name or ``EvalCase``) with ``base``'s observation,
    dynamics and reward; ``split`` ``"test"`` (reporting) or ``"val"`` (selection) scenes.
    ``metrics``: the per-episode metrics (another than ``episode_metrics``, such as
    ``failure_metrics``, needs ``per_episode``)."""
    if metrics is not episode_metrics and not per_episode:
        raise ValueError("metrics other than episode_metrics need per_episode=True")
    name = case if isinstance(case, str) else repr(case)
    case = CASES[case] if isinstance(case, str) else case
    params = case_params(case, base)
    key = _case_key(name, split)
    k_scene, k_run = jax.random.split(key)
    starts, goals = case_scenes(case, num_scenarios, k_scene, params.safe_distance)
    return _run(controller, starts, goals, params, k_run, per_episode, metrics)
