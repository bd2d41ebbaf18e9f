"""The multi-robot point-mass world of Section II-B, as a stateless gymnax-style environment.

Robots are a leading array axis. Dynamics are the multi-agent particle environments' double
integrator; the reward is Eq. (13); the local observation is Eq. (11) made team-size agnostic; the
global state for the centralized critic is Eq. (12).
"""

from __future__ import annotations

import math
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np
from flax import struct

from envs import scenarios as _scen

__all__ = [
    "EnvParams",
    "EnvState",
    "MultiRobotEnv",
    "obs_dim",
    "obs_layout",
    "validate_params",
    "validate_scene",
]


@struct.dataclass
class EnvParams:
    """World parameters. Fields marked static fix array shapes and cannot be traced."""

    num_robots: int = struct.field(pytree_node=False, default=3)
    """N, the team size (static)."""
    arena_half_size: float = 1.0
    """The arena is ``[-h, h]^2``; positions are clipped to it and the outward velocity zeroed."""
    dt: float = 0.1
    """Integration step in seconds (one front-end waypoint per step)."""
    damping: float = 0.25
    """Velocity damping per step, ``v' = (1 - damping) v + a dt``; in [0, 1)."""
    max_accel: float = 1.0
    """Acceleration scale: the action is clipped per axis to [-1, 1], then multiplied by this."""
    max_speed: float = 1.0
    """Speed cap applied to ``|v'|`` after the velocity update."""
    goal_radius: float = 0.1
    """A robot has reached its goal when ``|p - g| < goal_radius``."""
    safe_distance: float = 0.3
    """Two robots collide when their centres are closer than this (``r_safe`` of Eq. (11))."""
    r_th: float = 0.2
    """Safety-margin threshold of Eq. (13): penalized while ``0 <= |p_i - p_j| - safe < r_th``."""
    episode_length: int = 50
    """Time limit in steps; reaching it is a truncation, not a termination."""
    num_neighbors: int = struct.field(pytree_node=False, default=2)
    """k, the number of nearest other robots in each observation (static)."""
    sensing_radius: float = math.inf
    """Neighbours farther than this are masked out of the observation (default: unlimited)."""
    index_slots: int = struct.field(pytree_node=False, default=3)
    """The robot index is observed as a one-hot of ``i mod index_slots`` (0: index not observed).

    With the default 3, a policy trained on 3 robots sees the same code layout on 6 or 12, and
    robot i of a larger team reads the code of the trained actor ``i mod 3`` it runs on."""
    observe_neighbor_velocity: bool = struct.field(pytree_node=False, default=False)
    """Add each neighbour's relative velocity to its observation slot (paper: positions only)."""
    global_state_velocities: bool = struct.field(pytree_node=False, default=False)
    """Add all velocities to the critic's global state (paper, Eq. (12): positions and goals)."""
    goal_reward: float = 1.0
    """Eq. (13), case 1: reward while within ``goal_radius``."""
    collision_penalty: float = -0.35
    """Eq. (13), case 2: reward while colliding."""
    margin_penalty: float = -0.35
    """Eq. (13), case 3 offset: ``margin_penalty + margin_slope * d`` inside the safety margin."""
    margin_slope: float = 0.05
    """Eq. (13), case 3 slope on ``d`` = closest centre distance minus ``safe_distance``."""
    progress_scale: float = 1.0
    """Eq. (13), case 4: ``progress_scale * (d_goal(t-1) - d_goal(t))``."""
    goal_first: bool = struct.field(pytree_node=False, default=True)
    """Eq. (13)'s case order: the goal reward wins over the collision penalty (paper). ``False``
    puts the collision case first, so a robot parked on its goal still pays for being hit."""
    terminate_on_success: bool = struct.field(pytree_node=False, default=False)
    """End the episode (a true terminal) once every robot is within ``goal_radius`` at once.

    Off by default: with the paper's +1 per step at the goal, terminating would make finishing
    together worth less than hovering, so episodes end by the time limit only."""


@struct.dataclass
class EnvState:
    pos: jax.Array  # [n_robots, 2] positions
    vel: jax.Array  # [n_robots, 2] velocities
    goal: jax.Array  # [n_robots, 2] goal positions
    time: jax.Array  # [] int32, steps taken in this episode


def obs_dim(params: EnvParams) -> int:
    """Width of one robot's observation: index code, v, p, goal - p, k neighbour slots, r_safe."""
    slot = 5 if params.observe_neighbor_velocity else 3
    return params.index_slots + 6 + params.num_neighbors * slot + 1


def obs_layout(params: EnvParams) -> dict[str, slice]:
    """Named column slices of the observation (``index``, ``vel``, ``pos``, ``goal_rel``,
    ``neighbors`` -- k slots of [rel_pos(2), rel_vel(2) if observed, mask(1)] -- and ``r_safe``)."""
    slot = 5 if params.observe_neighbor_velocity else 3
    o = params.index_slots
    return {
        "index": slice(0, o),
        "vel": slice(o, o + 2),
        "pos": slice(o + 2, o + 4),
        "goal_rel": slice(o + 4, o + 6),
        "neighbors": slice(o + 6, o + 6 + params.num_neighbors * slot),
        "r_safe": slice(o + 6 + params.num_neighbors * slot, o + 7 + params.num_neighbors * slot),
    }


def _concrete(x: Any) -> bool:
    return not isinstance(x, jax.core.Tracer)


def validate_params(params: EnvParams) -> None:
    """Raises ``ValueError`` naming the field of an out-of-range parameter (concrete ones only)."""
    if not isinstance(params, EnvParams):
        raise TypeError(f"params must be an envs.EnvParams, got {type(params).__name__}")

    def check(name: str, ok: Any, want: str) -> None:
        value = getattr(params, name)
        if not _concrete(value):
            return
        if not bool(np.all(ok(np.asarray(value)))):
            raise ValueError(f"EnvParams.{name} must be {want}, got {value!r}")

    for name in ("num_robots", "num_neighbors", "index_slots", "episode_length"):
        value = getattr(params, name)
        if not _concrete(value):
            continue
        integral = isinstance(value, int | np.integer) or (
            np.ndim(value) == 0 and np.issubdtype(np.asarray(value).dtype, np.integer)
        )
        if not integral:
            raise TypeError(f"EnvParams.{name} must be an int, got {type(value).__name__}")
    check("num_robots", lambda v: v >= 1, ">= 1")
    check("num_neighbors", lambda v: v >= 0, ">= 0")
    check("index_slots", lambda v: v >= 0, ">= 0")
    check("episode_length", lambda v: v >= 1, ">= 1")
    for name in (
        "arena_half_size",
        "dt",
        "max_accel",
        "max_speed",
        "goal_radius",
        "safe_distance",
        "r_th",
    ):
        check(name, lambda v: np.isfinite(v) & (v > 0), "positive and finite")
    check("sensing_radius", lambda v: (v > 0) & ~np.isnan(v), "positive (inf: unlimited)")
    check("damping", lambda v: (v >= 0) & (v < 1), "in [0, 1)")
    for name in (
        "goal_reward",
        "collision_penalty",
        "margin_penalty",
        "margin_slope",
        "progress_scale",
    ):
        check(name, np.isfinite, "finite")
    if all(_concrete(getattr(params, f)) for f in ("arena_half_size", "safe_distance")):
        # 40% of the hexagonal-packing count of discs of diameter safe_distance in the arena:
        # the rejection sampler of scenarios.random separates that many reliably.
        side = 2 * float(params.arena_half_size)
        capacity = 0.9069 * side**2 / (math.pi * (float(params.safe_distance) / 2) ** 2)
        if params.num_robots > 0.4 * capacity:
            raise ValueError(
                f"EnvParams: arena_half_size={params.arena_half_size} is too small to place "
                f"num_robots={params.num_robots} robots safe_distance={params.safe_distance} apart "
                f"(at most {int(0.4 * capacity)} fit reliably)"
            )


def validate_scene(starts: Any, goals: Any, params: EnvParams) -> None:
    """Checks concrete starts/goals: shape, finiteness, inside the arena, pairwise separation."""
    n = params.num_robots
    for name, arr in (("starts", starts), ("goals", goals)):
        if not _concrete(arr):
            continue
        a = np.asarray(arr, dtype=np.float64)
        if a.shape != (n, 2):
            raise ValueError(f"{name} must have shape [num_robots={n}, 2], got {list(a.shape)}")
        bad = ~np.isfinite(a).all(axis=1)
        if bad.any():
            raise ValueError(f"{name}[{int(np.argmax(bad))}] is not finite: {a[np.argmax(bad)]}")
        h = float(params.arena_half_size)
        out = (np.abs(a) > h + 1e-9).any(axis=1)
        if out.any():
            i = int(np.argmax(out))
            raise ValueError(f"{name}[{i}] = {a[i].tolist()} is outside the arena [-{h}, {h}]^2")
        if n > 1:
            d = np.linalg.norm(a[:, None] - a[None], axis=-1)
            d[np.eye(n, dtype=bool)] = np.inf
            i, j = np.unravel_index(np.argmin(d), d.shape)
            if d[i, j] < float(params.safe_distance):
                raise ValueError(
                    f"{name}[{i}] and {name}[{j}] are {d[i, j]:.3f} apart, closer than "
                    f"safe_distance={params.safe_distance}"
                )


def _pairwise(pos: jax.Array) -> jax.Array:
    """``[N, N]`` centre distances with ``inf`` on the diagonal."""
    n = pos.shape[0]
    diff = pos[:, None, :] - pos[None, :, :]
    d = jnp.sqrt(jnp.sum(diff**2, axis=-1) + jnp.eye(n))  # +eye keeps sqrt'(0) finite
    return jnp.where(jnp.eye(n, dtype=bool), jnp.inf, d)


class MultiRobotEnv:
    """Stateless N-robot world: ``reset(key, params)`` and the six-value ``step``.

    ``step`` auto-resets finished episodes (gymnax convention) and returns the last observation
    of the finished episode in ``info["final_obs"]``; ``step_env`` is the bare transition.
    """

    @property
    def default_params(self) -> EnvParams:
        return EnvParams()

    @staticmethod
    def num_actions() -> int:
        return 2

    def obs_dim(self, params: EnvParams) -> int:
        return obs_dim(params)

    def global_state_dim(self, params: EnvParams) -> int:
        return params.num_robots * (6 if params.global_state_velocities else 4)

    # ------------------------------------------------------------------ reset
    def reset(self, key: jax.Array, params: EnvParams) -> tuple[jax.Array, EnvState]:
        """A new ``random`` scene (Section IV's training distribution), zero velocities."""
        validate_params(params)
        starts, goals = _scen.random(
            key, params.num_robots, params.arena_half_size, params.safe_distance
        )
        return self._start(starts, goals, params)

    def reset_to(
        self, starts: jax.Array, goals: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState]:
        """Starts from a given scene (``[N, 2]`` each) at zero velocity; validated when concrete."""
        validate_params(params)
        validate_scene(starts, goals, params)
        return self._start(
            jnp.asarray(starts, jnp.float32), jnp.asarray(goals, jnp.float32), params
        )

    def _start(
        self, starts: jax.Array, goals: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState]:
        state = EnvState(
            pos=starts.astype(jnp.float32),
            vel=jnp.zeros_like(starts, jnp.float32),
            goal=goals.astype(jnp.float32),
            time=jnp.zeros((), jnp.int32),
        )
        return self.get_obs(state, params), state

    # ------------------------------------------------------------------ step
    def step_env(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """One transition, no auto-reset: ``obs, state, reward, terminated, truncated, info``."""
        del key  # the world is deterministic given the action
        n = params.num_robots
        action = jnp.asarray(action, jnp.float32)
        if action.shape != (n, 2):
            raise ValueError(
                f"action must have shape [num_robots={n}, 2], got {list(action.shape)}"
            )
        invalid = ~jnp.isfinite(action).all(axis=-1)  # [N]
        action = jnp.where(invalid[:, None], 0.0, action)
        accel = jnp.clip(action, -1.0, 1.0) * params.max_accel
        vel = (1.0 - params.damping) * state.vel + accel * params.dt
        speed = jnp.linalg.norm(vel, axis=-1, keepdims=True)
        vel = vel * jnp.minimum(1.0, params.max_speed / jnp.maximum(speed, 1e-12))
        pos = state.pos + vel * params.dt
        h = params.arena_half_size
        hit_wall = jnp.abs(pos) > h
        pos = jnp.clip(pos, -h, h)
        vel = jnp.where(hit_wall, 0.0, vel)
        new = EnvState(pos=pos, vel=vel, goal=state.goal, time=state.time + 1)

        reward, info = self._reward(state, new, params)
        info["invalid_action"] = invalid
        all_reached = info["reached"].all()
        terminated = all_reached if params.terminate_on_success else jnp.zeros((), bool)
        truncated = (new.time >= params.episode_length) & ~terminated
        return self.get_obs(new, params), new, reward, terminated, truncated, info

    def step(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """``step_env`` then, where the episode ended, a fresh ``reset`` (gymnax auto-reset)."""
        k_step, k_reset = jax.random.split(key)
        obs, new, reward, terminated, truncated, info = self.step_env(k_step, state, action, params)
        obs_re, state_re = self.reset(k_reset, params)
        done = terminated | truncated
        info["final_obs"] = obs
        info["final_state"] = new
        state_out = jax.tree.map(lambda a, b: jnp.where(done, a, b), state_re, new)
        obs_out = jnp.where(done, obs_re, obs)
        return obs_out, state_out, reward, terminated, truncated, info

    def reset_batch(
        self, key: jax.Array, params: EnvParams, num_envs: int
    ) -> tuple[jax.Array, EnvState]:
        """``num_envs`` independent resets: obs ``[B, N, obs_dim]``, state leaves ``[B, ...]``."""
        return jax.vmap(self.reset, (0, None))(jax.random.split(key, num_envs), params)

    def step_batch(
        self, key: jax.Array, state: EnvState, action: jax.Array, params: EnvParams
    ) -> tuple[jax.Array, EnvState, jax.Array, jax.Array, jax.Array, dict[str, jax.Array]]:
        """``step`` over a batch of worlds (``action [B, N, 2]``) with one gated reset.

        Same results as ``vmap(step)`` in distribution, but the reset is drawn only when some world
        has finished (``lax.cond`` on the batch, not a per-world select), so worlds whose episodes
        end together, as with the default time limit, pay for one reset per episode, not per step.
        """
        k_step, k_reset = jax.random.split(key)
        b = action.shape[0]
        obs, new, reward, terminated, truncated, info = jax.vmap(self.step_env, (None, 0, 0, None))(
            k_step, state, action, params
        )
        done = terminated | truncated  # [B]
        info["final_obs"] = obs
        info["final_state"] = new

        def do_reset(operand):
            obs, new = operand
            obs_re, state_re = self.reset_batch(k_reset, params, b)
            sel = lambda a, c: jnp.where(done.reshape((b,) + (1,) * (a.ndim - 1)), a, c)
            return sel(obs_re, obs), jax.tree.map(sel, state_re, new)

        obs, new = jax.lax.cond(done.any(), do_reset, lambda operand: operand, (obs, new))
        return obs, new, reward, terminated, truncated, info

    def _reward(
        self, old: EnvState, new: EnvState, params: EnvParams
    ) -> tuple[jax.Array, dict[str, jax.Array]]:
        """Eq. (13) per robot on the new state, cases in the paper's order (collision first when
        ``goal_first`` is False)."""
        d_goal = jnp.linalg.norm(new.pos - new.goal, axis=-1)
        d_goal_old = jnp.linalg.norm(old.pos - old.goal, axis=-1)
        reached = d_goal < params.goal_radius
        dist = _pairwise(new.pos)  # [N, N]
        margin = dist.min(axis=1) - params.safe_distance  # [N], +inf for N = 1
        collide = margin < 0
        near = (margin >= 0) & (margin < params.r_th)
        shaped = jnp.where(
            near,
            params.margin_penalty + params.margin_slope * jnp.where(near, margin, 0.0),
            params.progress_scale * (d_goal_old - d_goal),
        )
        if params.goal_first:
            reward = jnp.where(
                reached, params.goal_reward, jnp.where(collide, params.collision_penalty, shaped)
            )
        else:
            reward = jnp.where(
                collide, params.collision_penalty, jnp.where(reached, params.goal_reward, shaped)
            )
        pair_collide = jnp.triu(dist < params.safe_distance, k=1)
        info = {
            "reached": reached,  # [N] within goal_radius now
            "collisions": collide,  # [N] closer than safe_distance to some robot now
            "collision_pairs": pair_collide.sum().astype(jnp.int32),  # [] pairs in collision
            "min_distance": dist.min(),  # [] smallest pairwise centre distance (inf if N = 1)
            "goal_distance": d_goal,  # [N]
        }
        return reward.astype(jnp.float32), info

    # ------------------------------------------------------------------ views
    def get_obs(self, state: EnvState, params: EnvParams) -> jax.Array:
        """Eq. (11) for every robot: ``[N, obs_dim]``.

        Layout: one-hot of ``i mod index_slots``; own velocity; own position; goal minus position;
        for each of the k nearest others (sorted by distance), relative position
        (``p_j - p_i``), relative velocity if enabled, and a 1/0 mask (0: absent or beyond
        ``sensing_radius``; masked slots are zero); ``safe_distance``.
        """
        n, k = params.num_robots, params.num_neighbors
        idx = jnp.arange(n)
        parts = []
        if params.index_slots:
            parts.append(jax.nn.one_hot(idx % params.index_slots, params.index_slots))
        parts += [state.vel, state.pos, state.goal - state.pos]
        if k:
            dist = _pairwise(state.pos)  # [N, N]
            kk = min(k, n - 1)
            if kk > 0:
                neg, nbr = jax.lax.top_k(-dist, kk)  # [N, kk] nearest first
                d = -neg
                visible = (d <= params.sensing_radius)[..., None]
                rel_p = state.pos[nbr] - state.pos[:, None, :]
                fields = [rel_p]
                if params.observe_neighbor_velocity:
                    fields.append(state.vel[nbr] - state.vel[:, None, :])
                slot = jnp.concatenate(fields, axis=-1) * visible
                slot = jnp.concatenate([slot, visible.astype(slot.dtype)], axis=-1)
            else:
                slot = jnp.zeros((n, 0, 5 if params.observe_neighbor_velocity else 3))
            pad = k - slot.shape[1]
            slot = jnp.pad(slot, ((0, 0), (0, pad), (0, 0)))
            parts.append(slot.reshape(n, -1))
        parts.append(jnp.full((n, 1), params.safe_distance, jnp.float32))
        return jnp.concatenate([p.astype(jnp.float32) for p in parts], axis=-1)

    def global_state(self, state: EnvState, params: EnvParams) -> jax.Array:
        """Eq. (12): all positions then all goals (then velocities if enabled), flat ``[N*4]``."""
        parts = [state.pos.reshape(-1), state.goal.reshape(-1)]
        if params.global_state_velocities:
            parts.append(state.vel.reshape(-1))
        return jnp.concatenate(parts)
