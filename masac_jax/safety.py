"""A decentralized safety filter on a front-end's actions: an option, reported in its own rows.

Local information only: the filter for robot i reads robot i's own observation row and nothing
else, exactly what its policy reads (its velocity and the k nearest *visible* neighbours' relative
positions and velocities, within the sensing radius). No global state, no other robot's goal or
action, no communication; a robot outside the sensing radius (or beyond the k nearest) does not
exist for it. The filter of robot i:

1. turns the policy's action ``a`` into the velocity it would produce, the world's law
   ``v_des = (1 - damping) v + clip(a, -1, 1) max_accel dt`` with ``|v_des|`` capped at
   ``max_speed``;
2. projects ``v_des`` (the closest velocity) onto the permitted velocities: half-planes against
   the visible neighbours, each robot taking half of the avoidance (reciprocity), intersected with
   the velocities the world reaches in one step from ``v`` (the box ``(1 - damping) v +- max_accel
   dt`` per axis, inside ``|v'| <= max_speed``). The half-planes are ORCA's
   (:func:`masac_jax.baselines.rvo2.orca_lines`, radius ``safe_distance / 2 + margin``, horizon
   ``time_horizon``; method ``"orca"``) or discrete-time control-barrier-function ones (method
   ``"cbf"``). The projection is RVO2's ``linearProgram2`` with the box first; when no velocity of
   the box satisfies every half-plane, ``linearProgram3`` with the box kept hard picks the
   reachable velocity of least largest violation;
3. inverts the world's law: the action ``(v_new - (1 - damping) v) / (max_accel dt)``, in
   ``[-1, 1]``.

When ``v_des`` already satisfies every half-plane (in particular when no neighbour is visible),
the policy's action is returned unchanged (clipped to ``[-1, 1]``; an action with a non-finite
entry reads as zero, as in the world). The filter needs the neighbours' relative velocities in
the observation (``EnvParams.observe_neighbor_velocity=True``); it reads the slots through
``envs.obs_layout``, so either ``obs_mode`` and the ``observe_neighbor_gap`` option work, and
slots with mask 0 are ignored.

Example::

    from masac_jax import HybridPlanner, load_pretrained
    from masac_jax.safety import SafetyFilter, SafetyOptions

    policy = load_pretrained()
    safe = SafetyFilter(policy, policy.env_params(3), SafetyOptions(margin=0.02))
    actions = safe.act(obs)  # obs [..., N, obs_dim] -> [..., N, 2]
    planner = HybridPlanner(safe, env=policy.env_fields)  # the policy's world for the planner
"""

from __future__ import annotations

import dataclasses
import math
from collections.abc import Callable
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import EnvParams, EnvState, obs_layout
from masac_jax.baselines.orca import world_config
from masac_jax.baselines.rvo2 import linear_program2, linear_program3, orca_lines

__all__ = ["METHODS", "SafetyFilter", "SafetyOptions", "filter_actions"]

METHODS = ("orca", "cbf")
"""The half-planes a :class:`SafetyFilter` projects onto."""

FILTER_FIELDS = (
    "obs_mode",
    "index_slots",
    "num_neighbors",
    "observe_neighbor_velocity",
    "observe_neighbor_gap",
    "safe_distance",
    "dt",
    "damping",
    "max_accel",
    "max_speed",
)
"""EnvParams fields the filter reads (the observation layout and the dynamics it inverts)."""

_BOX = 4  # the reachable-velocity box: four hard lines ahead of the neighbours' half-planes


@dataclasses.dataclass(frozen=True)
class SafetyOptions:
    """Options of :class:`SafetyFilter`. Hashable (a static argument); out-of-range values raise
    ``ValueError`` naming the field at construction."""

    method: str = "orca"
    """``"orca"``: ORCA's reciprocal half-planes (velocities collision-free for ``time_horizon``
    if both robots keep them); ``"cbf"``: discrete-time control barrier function half-planes on
    the gap ``h = |p_j - p_i| - (safe_distance + 2 margin)``, ``h' >= (1 - cbf_rate) h``."""
    margin: float = 0.02
    """Added to each robot's radius ``safe_distance / 2`` (m), finite and >= 0."""
    time_horizon: float = 1.0
    """ORCA's tau (s), finite and > 0 (method ``"orca"``)."""
    cbf_rate: float = 0.5
    """The fraction of the gap that may close in one step, in (0, 1] (method ``"cbf"``)."""

    def __post_init__(self) -> None:
        if self.method not in METHODS:
            raise ValueError(
                f"SafetyOptions.method must be one of {list(METHODS)}, got {self.method!r}"
            )

        def check(name: str, ok: Callable[[float], bool], want: str) -> None:
            value = getattr(self, name)
            if isinstance(value, bool) or not isinstance(
                value, int | float | np.integer | np.floating
            ):
                raise ValueError(f"SafetyOptions.{name} must be a number, got {value!r}")
            if not (math.isfinite(value) and ok(float(value))):
                raise ValueError(f"SafetyOptions.{name} must be {want}, got {value!r}")

        check("margin", lambda v: v >= 0, "finite and >= 0")
        check("time_horizon", lambda v: v > 0, "finite and > 0")
        check("cbf_rate", lambda v: 0 < v <= 1, "in (0, 1]")


def _concrete_params(params: EnvParams) -> dict[str, Any]:
    out = {}
    for name in FILTER_FIELDS:
        value = getattr(params, name)
        if isinstance(value, jax.core.Tracer):
            raise TypeError(
                f"the safety filter needs concrete EnvParams; EnvParams.{name} is traced"
            )
        out[name] = value
    return out


def _check_params(params: EnvParams) -> None:
    if not isinstance(params, EnvParams):
        raise TypeError(f"params must be an envs.EnvParams, got {type(params).__name__}")
    if not params.observe_neighbor_velocity:
        raise ValueError(
            "the safety filter reads the neighbours' relative velocities: it needs "
            "EnvParams.observe_neighbor_velocity=True"
        )
    _concrete_params(params)


def _box_lines(center: jax.Array, half: Any) -> tuple[jax.Array, jax.Array]:
    """The box ``|v - center| <= half`` per axis as four lines (permitted side on the left)."""
    dirs = jnp.array([[0.0, 1.0], [0.0, -1.0], [-1.0, 0.0], [1.0, 0.0]], jnp.float32)
    offsets = jnp.array([[1.0, 0.0], [-1.0, 0.0], [0.0, 1.0], [0.0, -1.0]], jnp.float32)
    return dirs, center[None] + half * offsets


def _cbf_lines(
    vel: jax.Array, rel_pos: jax.Array, rel_vel: jax.Array, gap: jax.Array, rate: float, dt: Any
) -> tuple[jax.Array, jax.Array]:
    """Half-planes ``n . v' <= n . (v + v_j) / 2 + rate h / (2 dt)``, ``n = unit(p_j - p_i)``:
    the linearized ``h' >= (1 - rate) h`` when the neighbour changes its velocity by the opposite
    of robot i's change (half the avoidance each). ``[k, 2]`` each, permitted side on the left."""
    dist = jnp.linalg.norm(rel_pos, axis=-1, keepdims=True)  # [k, 1]
    n = jnp.where(dist > 0, rel_pos / jnp.where(dist > 0, dist, 1.0), jnp.array([1.0, 0.0]))
    bound = jnp.sum(n * (vel[None] + 0.5 * rel_vel), axis=-1) + rate * gap / (2 * dt)  # [k]
    return jnp.stack([-n[:, 1], n[:, 0]], axis=-1), bound[:, None] * n


def _filter_row(
    obs: jax.Array, action: jax.Array, params: EnvParams, options: SafetyOptions
) -> jax.Array:
    """One robot: its observation ``[obs_dim]`` and its policy's action ``[2]`` -> ``[2]``."""
    lay, k = obs_layout(params), params.num_neighbors
    f32 = jnp.float32
    action = jnp.where(jnp.isfinite(action).all(), jnp.clip(action, -1.0, 1.0), 0.0)
    if k == 0:
        return action
    vel = obs[lay["vel"]]
    slots = obs[lay["neighbors"]].reshape(k, -1)  # [k, rel_pos, rel_vel, (gap,) mask]
    visible = slots[:, -1] > 0.5
    rel_pos = jnp.where(visible[:, None], slots[:, :2], 0.0)
    rel_vel = jnp.where(visible[:, None], slots[:, 2:4], 0.0)

    center = (1.0 - f32(params.damping)) * vel
    step = f32(params.max_accel) * f32(params.dt)
    speed = f32(params.max_speed)
    v_raw = center + action * step
    norm = jnp.linalg.norm(v_raw)
    v_des = v_raw * jnp.minimum(1.0, speed / jnp.maximum(norm, 1e-12))

    if options.method == "orca":
        config = world_config(
            params,
            options.margin,
            time_horizon=options.time_horizon,
            max_speed=float(params.max_speed),
        )
        dirs, points = orca_lines(jnp.zeros(2, f32), vel, rel_pos, vel[None] + rel_vel, config)
    else:
        gap = jnp.linalg.norm(rel_pos, axis=-1) - (params.safe_distance + 2 * options.margin)
        dirs, points = _cbf_lines(vel, rel_pos, rel_vel, gap, options.cbf_rate, params.dt)
    det = dirs[:, 0] * (points[:, 1] - v_des[1]) - dirs[:, 1] * (points[:, 0] - v_des[0])
    intervene = jnp.any(visible & (det > 0))

    box_dirs, box_points = _box_lines(center, step)
    all_dirs = jnp.concatenate([box_dirs, dirs])  # [4 + k, 2], the box first
    all_points = jnp.concatenate([box_points, points])
    mask = jnp.concatenate([jnp.ones(_BOX, bool), visible])
    failed, fail_line, v_new = linear_program2(all_dirs, all_points, mask, speed, v_des)
    relaxed = linear_program3(all_dirs, all_points, mask, fail_line, speed, v_new, num_hard=_BOX)
    v_new = jnp.where(failed, relaxed, v_new)
    filtered = jnp.clip((v_new - center) / step, -1.0, 1.0)
    return jnp.where(intervene, filtered, action)


def filter_actions(
    obs: jax.Array, actions: jax.Array, params: EnvParams, options: SafetyOptions
) -> jax.Array:
    """The filtered actions ``[..., N, 2]`` of actions ``[..., N, 2]`` taken on observations
    ``[..., N, obs_dim]``, each robot from its own row only (see the module docstring)."""
    _check_params(params)
    obs = jnp.asarray(obs, jnp.float32)
    actions = jnp.asarray(actions, jnp.float32)
    if obs.shape[:-1] != actions.shape[:-1] or actions.shape[-1:] != (2,):
        raise ValueError(
            f"actions must have shape {list(obs.shape[:-1]) + [2]} for observations "
            f"{list(obs.shape)}, got {list(actions.shape)}"
        )
    row = lambda o, a: _filter_row(o, a, params, options)
    rows = jax.vmap(row)(obs.reshape(-1, obs.shape[-1]), actions.reshape(-1, 2))
    return rows.reshape(actions.shape)


class SafetyFilter:
    """A front-end whose actions are a policy's, filtered (:func:`filter_actions`).

    ``policy``: a ``Policy``, anything with ``act(obs)``, or a callable ``obs [..., N, obs_dim]
    -> actions [..., N, 2]``; ``params``: the world it acts in (concrete; its observation layout
    and dynamics are read, not its team size, so one filter serves any team);
    ``options``: :class:`SafetyOptions`. ``act(obs)`` maps ``[..., N, obs_dim]`` to
    ``[..., N, 2]`` (jit- and vmap-able); ``controller(key, obs, state)`` is the rollout
    controller (it reads ``obs`` only). Raises ``ValueError`` for params without the
    neighbours' relative velocities, or that differ from a ``Policy``'s own fields.
    """

    def __init__(self, policy: Any, params: EnvParams, options: SafetyOptions | None = None):
        _check_params(params)
        if callable(getattr(policy, "check_params", None)):
            policy.check_params(params)
        act = getattr(policy, "act", None)
        if not callable(act):
            if not callable(policy):
                raise TypeError(
                    "policy must have act(obs) or be a callable obs -> actions, got "
                    f"{type(policy).__name__}"
                )
            act = policy
        self.policy = policy
        self.params = params
        self.options = SafetyOptions() if options is None else options
        if not isinstance(self.options, SafetyOptions):
            raise TypeError(f"options must be a SafetyOptions, got {type(self.options).__name__}")
        self._act = act

    def act(self, obs: jax.Array) -> jax.Array:
        obs = jnp.asarray(obs, jnp.float32)
        return filter_actions(obs, self._act(obs), self.params, self.options)

    def controller(self, key: jax.Array, obs: jax.Array, state: EnvState) -> jax.Array:
        """Rollout controller: the filtered actions from each robot's own observation."""
        del key, state
        return self.act(obs)

    def check_params(self, params: EnvParams) -> None:
        """``ValueError`` naming the first field the filter reads (observation layout, dynamics)
        where the world ``params`` differs from the filter's."""
        mine, theirs = _concrete_params(self.params), _concrete_params(params)
        for name in FILTER_FIELDS:
            if mine[name] != theirs[name]:
                raise ValueError(
                    f"EnvParams.{name}={theirs[name]!r} differs from the safety filter's "
                    f"{name}={mine[name]!r}"
                )

    def __repr__(self) -> str:
        return f"SafetyFilter({type(self.policy).__name__}, {self.options})"
