"""Actor and critic networks (Section II-A, Section IV-A's sizes).

Actors are decentralized: one per robot, parameters stacked on a leading robot axis and applied
with ``vmap`` (or one shared set); each sees only its robot's local observation. The critic is the
centralized twin soft Q network on the global state, all observations and the joint action.
"""

from __future__ import annotations

from collections.abc import Sequence

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = ["Actor", "Critic", "squashed_gaussian", "ActorCritic"]


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for w in self.hidden:
            x = nn.relu(nn.Dense(w)(x))
        return nn.Dense(self.out)(x)


class Actor(nn.Module):
    """Gaussian policy head: observation ``[..., obs_dim]`` -> ``(mean, log_std)`` ``[..., 2]``."""

    hidden: Sequence[int]
    action_dim: int = 2
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        out = MLP(self.hidden, 2 * self.action_dim)(obs)
        mean, log_std = jnp.split(out, 2, axis=-1)
        log_std = jnp.clip(log_std, self.log_std_min, self.log_std_max)
        return mean, log_std


def squashed_gaussian(mean: jax.Array, log_std: jax.Array) -> distrax.Distribution:
    """Eq. (10): ``a = tanh(mu + sigma * eps)``, as a distrax tanh-transformed diagonal Gaussian."""
    base = distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))
    return distrax.Transformed(base, distrax.Block(distrax.Tanh(), ndims=1))


class Critic(nn.Module):
    """One soft Q network: ``(global_state, obs [N, d], action [N, 2])`` -> ``[heads]``.

    Its first layer reads the concatenation, so the joint action enters linearly before the
    non-linearities (the usual centralized-critic form)."""

    hidden: Sequence[int]
    heads: int

    @nn.compact
    def __call__(self, gstate: jax.Array, obs: jax.Array, action: jax.Array) -> jax.Array:
        lead = gstate.shape[:-1]
        x = jnp.concatenate(
            [gstate, obs.reshape(lead + (-1,)), action.reshape(lead + (-1,))], axis=-1
        )
        return MLP(self.hidden, self.heads)(x)


class ActorCritic:
    """Initialises and applies the stacked actors and the twin critic of one team.

    ``actor_params`` leaves have a leading robot axis ``[N, ...]`` (``[1, ...]`` when shared);
    ``critic_params`` leaves have a leading twin axis ``[2, ...]``.
    """

    def __init__(
        self,
        num_robots: int,
        obs_dim: int,
        gstate_dim: int,
        actor_hidden: Sequence[int],
        critic_hidden: Sequence[int],
        critic_mode: str = "per_robot",
        share_actor: bool = False,
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
    ):
        self.num_robots = num_robots
        self.obs_dim = obs_dim
        self.gstate_dim = gstate_dim
        self.num_actors = 1 if share_actor else num_robots
        self.actor = Actor(tuple(actor_hidden), 2, log_std_min, log_std_max)
        self.critic_mode = critic_mode
        heads = num_robots if critic_mode == "per_robot" else 1
        self.critic = Critic(tuple(critic_hidden), heads)

    def init(self, key: jax.Array) -> tuple[dict, dict]:
        ka, kc = jax.random.split(key)
        obs = jnp.zeros((self.obs_dim,))
        actor_params = jax.vmap(self.actor.init, (0, None))(
            jax.random.split(ka, self.num_actors), obs
        )
        n = self.num_robots
        args = (jnp.zeros((self.gstate_dim,)), jnp.zeros((n, self.obs_dim)), jnp.zeros((n, 2)))
        critic_params = jax.vmap(lambda k: self.critic.init(k, *args))(jax.random.split(kc, 2))
        return actor_params, critic_params

    def actor_dist(self, actor_params: dict, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        """``obs [..., N, obs_dim]`` -> mean, log_std ``[..., N, 2]`` (robot i: actor i mod A)."""
        n = obs.shape[-2]
        idx = jnp.arange(n) % self.num_actors
        per_robot = jax.tree.map(lambda p: p[idx], actor_params)  # [N, ...]
        lead = obs.shape[:-2]
        flat = jnp.moveaxis(obs.reshape((-1, n, obs.shape[-1])), 1, 0)  # [N, B, d]
        mean, log_std = jax.vmap(self.actor.apply)(per_robot, flat)  # [N, B, 2]
        mean = jnp.moveaxis(mean, 0, 1).reshape(lead + (n, 2))
        log_std = jnp.moveaxis(log_std, 0, 1).reshape(lead + (n, 2))
        return mean, log_std

    def sample(
        self, actor_params: dict, obs: jax.Array, key: jax.Array
    ) -> tuple[jax.Array, jax.Array]:
        """Reparameterized actions ``[..., N, 2]`` and their log-probabilities ``[..., N]``."""
        mean, log_std = self.actor_dist(actor_params, obs)
        return squashed_gaussian(mean, log_std).sample_and_log_prob(seed=key)

    def deterministic(self, actor_params: dict, obs: jax.Array) -> jax.Array:
        """``tanh(mean)``, the evaluation action."""
        return jnp.tanh(self.actor_dist(actor_params, obs)[0])

    def _ego(self, gstate: jax.Array, obs: jax.Array, action: jax.Array, i):
        """Reorders robots so that robot ``i`` comes first (its own frame of the joint input)."""
        n = self.num_robots
        idx = (i + jnp.arange(n)) % n
        lead = gstate.shape[:-1]
        blocks = gstate.reshape(lead + (-1, n, 2))[..., idx, :]  # [.., pos/goal/vel, N, 2]
        return blocks.reshape(lead + (-1,)), obs[..., idx, :], action[..., idx, :]

    def q_all(self, critic_params: dict, gstate: jax.Array, obs: jax.Array, action: jax.Array):
        """Both twins' Q values ``[2, ..., H]``: H = N per-robot values, 1 for ``team``."""
        apply = jax.vmap(self.critic.apply, (0, None, None, None))
        if self.critic_mode != "ego":
            return apply(critic_params, gstate, obs, action)
        qs = [
            apply(critic_params, *self._ego(gstate, obs, action, i))[..., 0]
            for i in range(self.num_robots)
        ]
        return jnp.stack(qs, axis=-1)

    def q_of(
        self, critic_params: dict, gstate: jax.Array, obs: jax.Array, action: jax.Array, i: int
    ) -> jax.Array:
        """Robot ``i``'s twin Q values ``[2, ...]`` (the team Q for ``team``)."""
        apply = jax.vmap(self.critic.apply, (0, None, None, None))
        if self.critic_mode == "ego":
            return apply(critic_params, *self._ego(gstate, obs, action, i))[..., 0]
        q = apply(critic_params, gstate, obs, action)
        return q[..., 0] if self.critic_mode == "team" else q[..., i]
