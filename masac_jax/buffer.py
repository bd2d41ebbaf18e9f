"""A uniform replay buffer on device: fixed-capacity ring of joint transitions.

Each write adds one vectorized env step (``num_envs`` transitions) with a single
``dynamic_update_slice``; the capacity is a multiple of ``num_envs`` so writes never wrap inside
a slice. Sampling draws uniform indices below the fill level.
"""

from __future__ import annotations

import jax
import jax.numpy as jnp
from flax import struct

from masac_jax.networks import CriticInput

__all__ = ["BufferState", "Transition", "buffer_add", "buffer_init", "buffer_sample"]


@struct.dataclass
class Transition:
    """One joint transition (Algorithm 1, line 10); a batch adds leading axes.

    Besides the local observations, it keeps the true state the centralized critics read
    (positions, velocities, goals and the active slots; Eq. (12) is built from them)."""

    obs: jax.Array  # [N, obs_dim] local observations o_t
    action: jax.Array  # [N, 2] joint action a_t
    reward: jax.Array  # [N] per-robot rewards r_t (0 for inactive slots)
    next_obs: jax.Array  # [N, obs_dim] o_{t+1} (before any auto-reset)
    terminated: jax.Array  # [] true terminal: no bootstrap (a truncation bootstraps)
    pos: jax.Array  # [N, 2] positions at t
    vel: jax.Array  # [N, 2] velocities at t
    next_pos: jax.Array  # [N, 2] positions at t+1 (before any auto-reset)
    next_vel: jax.Array  # [N, 2] velocities at t+1
    goal: jax.Array  # [N, 2] goals
    active: jax.Array  # [N] bool, the slots holding the team

    def critic_input(self) -> CriticInput:
        return CriticInput(self.obs, self.pos, self.vel, self.goal, self.active)

    def next_critic_input(self) -> CriticInput:
        return CriticInput(self.next_obs, self.next_pos, self.next_vel, self.goal, self.active)


@struct.dataclass
class BufferState:
    data: Transition  # leaves [capacity, ...]
    ptr: jax.Array  # [] int32 next write row
    size: jax.Array  # [] int32 rows filled


def buffer_init(example: Transition, capacity: int) -> BufferState:
    """An empty buffer shaped like ``example`` (one unbatched transition)."""
    data = jax.tree.map(lambda x: jnp.zeros((capacity,) + x.shape, x.dtype), example)
    return BufferState(data=data, ptr=jnp.zeros((), jnp.int32), size=jnp.zeros((), jnp.int32))


def buffer_add(state: BufferState, batch: Transition) -> BufferState:
    """Writes a ``[E, ...]`` batch at the pointer (``capacity % E == 0``)."""
    e = jax.tree.leaves(batch)[0].shape[0]
    capacity = jax.tree.leaves(state.data)[0].shape[0]
    data = jax.tree.map(
        lambda buf, x: jax.lax.dynamic_update_slice_in_dim(buf, x.astype(buf.dtype), state.ptr, 0),
        state.data,
        batch,
    )
    return BufferState(
        data=data,
        ptr=(state.ptr + e) % capacity,
        size=jnp.minimum(state.size + e, capacity),
    )


def buffer_sample(state: BufferState, key: jax.Array, batch_size: int) -> Transition:
    """``batch_size`` transitions drawn uniformly (with replacement) from the filled rows."""
    idx = jax.random.randint(key, (batch_size,), 0, jnp.maximum(state.size, 1))
    return jax.tree.map(lambda buf: buf[idx], state.data)
