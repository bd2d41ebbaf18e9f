"""Actor and critic networks (Section II-A; Section IV-A's sizes), shared by every learner.

Actors are decentralized: each sees only its robot's local observation. They are one shared set
of parameters or one per robot slot, stacked on a leading axis and applied with ``vmap``. Two
kinds: the tanh-Gaussian of Eq. (10) (MASAC, MAAC) and a deterministic tanh actor (MADDPG,
MATD3).

Critics are centralized (they see the true state of every robot during training) and come in two
families, chosen by ``critic`` in the config:

* *local* critics give robot i's Q from robot i's own view (its observation and action) plus the
  other active robots in its ego frame (relative position, relative velocity, their goal offset,
  their action): ``knn`` concatenates the ``critic_neighbors`` nearest, ``deepsets`` pools an
  encoding of all of them (mean and max), ``attention`` is MAAC's multi-head attention over the
  others' observation-action encodings. They do not depend on the team size, so one critic serves
  every team a padded world holds.
* *global* critics read Eq. (12)'s global state, every observation and the joint action of a
  fixed-size team: ``per_robot`` (one Q head per robot, Algorithm 1's theta_i) and ``team`` (one Q
  of the summed reward, the text's "total Q values").

Every critic returns ``[heads, B, N]`` Q values (``heads`` = 2 twins for MASAC and MATD3, 1 for
MADDPG and MAAC; the team critic repeats its value for every robot).
"""

from __future__ import annotations

import math
from collections.abc import Sequence
from typing import Any, NamedTuple

import distrax
import flax.linen as nn
import jax
import jax.numpy as jnp

__all__ = [
    "CRITICS",
    "LOCAL_CRITICS",
    "Actors",
    "CriticInput",
    "Critics",
    "squashed_gaussian",
]

LOCAL_CRITICS = ("knn", "deepsets", "attention")
CRITICS = LOCAL_CRITICS + ("per_robot", "team")
NEIGHBOR_FEATURES = 8  # p_j - p_i, v_j - v_i, g_j - p_j, a_j


class CriticInput(NamedTuple):
    """What a centralized critic may read of one joint transition (a batch adds leading axes)."""

    obs: jax.Array  # [N, obs_dim] local observations
    pos: jax.Array  # [N, 2] true positions
    vel: jax.Array  # [N, 2] true velocities
    goal: jax.Array  # [N, 2] goals
    active: jax.Array  # [N] bool, slots holding the team


class MLP(nn.Module):
    hidden: Sequence[int]
    out: int

    @nn.compact
    def __call__(self, x: jax.Array) -> jax.Array:
        for w in self.hidden:
            x = nn.relu(nn.Dense(w)(x))
        return nn.Dense(self.out)(x)


# ----------------------------------------------------------------------------- actors


class GaussianHead(nn.Module):
    """Observation ``[..., obs_dim]`` -> ``(mean, log_std)`` ``[..., 2]`` (Eq. (10))."""

    hidden: Sequence[int]
    log_std_min: float = -5.0
    log_std_max: float = 2.0

    @nn.compact
    def __call__(self, obs: jax.Array) -> tuple[jax.Array, jax.Array]:
        mean, log_std = jnp.split(MLP(self.hidden, 4)(obs), 2, axis=-1)
        return mean, jnp.clip(log_std, self.log_std_min, self.log_std_max)


class DeterministicHead(nn.Module):
    """Observation ``[..., obs_dim]`` -> pre-tanh action ``[..., 2]`` (MADDPG's mu)."""

    hidden: Sequence[int]

    @nn.compact
    def __call__(self, obs: jax.Array) -> jax.Array:
        return MLP(self.hidden, 2)(obs)


def squashed_gaussian(mean: jax.Array, log_std: jax.Array) -> distrax.Distribution:
    """Eq. (10): ``a = tanh(mu + sigma * eps)``, as a distrax tanh-transformed diagonal Gaussian."""
    base = distrax.MultivariateNormalDiag(mean, jnp.exp(log_std))
    return distrax.Transformed(base, distrax.Block(distrax.Tanh(), ndims=1))


class Actors:
    """The decentralized actors of a team: ``kind`` ``"gaussian"`` or ``"deterministic"``.

    ``params`` leaves have a leading actor axis ``[A, ...]``: ``A = 1`` when shared, otherwise one
    per robot slot; robot ``i`` runs actor ``i mod A`` on its own observation.

    ``action_range`` (Gaussian actors; our addition, 1 is Eq. (10)): actions are
    ``clip(action_range * tanh(u), -1, 1)``, so the world's bound is reached at a finite mean
    instead of only as ``mu -> inf``; the log-probability is that of ``action_range * tanh(u)``
    before the clip (``tanh``'s density minus ``2 log action_range``).
    """

    def __init__(
        self,
        kind: str,
        hidden: Sequence[int],
        num_actors: int,
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        action_range: float = 1.0,
    ):
        if kind not in ("gaussian", "deterministic"):
            raise ValueError(f"actor kind must be 'gaussian' or 'deterministic', got {kind!r}")
        self.kind = kind
        self.hidden = tuple(int(w) for w in hidden)
        self.num_actors = int(num_actors)
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)
        self.action_range = float(action_range)
        if not (self.action_range >= 1.0 and math.isfinite(self.action_range)):
            raise ValueError(f"action_range must be a finite number >= 1, got {action_range!r}")
        if kind != "gaussian" and self.action_range != 1.0:
            raise ValueError("action_range other than 1 is defined for Gaussian actors only")
        self.net = (
            GaussianHead(self.hidden, self.log_std_min, self.log_std_max)
            if kind == "gaussian"
            else DeterministicHead(self.hidden)
        )

    def init(self, key: jax.Array, obs_dim: int) -> Any:
        keys = jax.random.split(key, self.num_actors)
        return jax.vmap(self.net.init, (0, None))(keys, jnp.zeros((obs_dim,)))

    def apply(self, params: Any, obs: jax.Array) -> Any:
        """``obs [..., N, d]`` -> the head's outputs ``[..., N, 2]`` (a tuple for Gaussian)."""
        n = obs.shape[-2]
        if self.num_actors == 1:
            return self.net.apply(jax.tree.map(lambda p: p[0], params), obs)
        idx = jnp.arange(n) % self.num_actors
        per_robot = jax.tree.map(lambda p: p[idx], params)  # [N, ...]
        moved = jnp.moveaxis(obs, -2, 0)  # [N, ..., d]
        out = jax.vmap(self.net.apply)(per_robot, moved)
        return jax.tree.map(lambda x: jnp.moveaxis(x, 0, -2), out)

    def sample(self, params: Any, obs: jax.Array, key: jax.Array) -> tuple[jax.Array, jax.Array]:
        """Gaussian actors: reparameterized actions ``[..., N, 2]`` and log-probs ``[..., N]``."""
        mean, log_std = self.apply(params, obs)
        a, logp = squashed_gaussian(mean, log_std).sample_and_log_prob(seed=key)
        if self.action_range == 1.0:
            return a, logp
        widened = jnp.clip(self.action_range * a, -1.0, 1.0)
        return widened, logp - a.shape[-1] * math.log(self.action_range)

    def deterministic(self, params: Any, obs: jax.Array) -> jax.Array:
        """The evaluation action ``tanh(mean)`` (Gaussian, times ``action_range`` and clipped
        to the bound) or ``tanh(mu)`` (deterministic)."""
        out = self.apply(params, obs)
        if self.kind != "gaussian":
            return jnp.tanh(out)
        if self.action_range == 1.0:
            return jnp.tanh(out[0])
        return jnp.clip(self.action_range * jnp.tanh(out[0]), -1.0, 1.0)


# ----------------------------------------------------------------------------- critics


def ego_neighbors(inp: CriticInput, action: jax.Array) -> tuple[jax.Array, jax.Array]:
    """Every robot's view of every other: features ``[..., N, N, 8]`` (row i, column j:
    ``p_j - p_i, v_j - v_i, g_j - p_j, a_j``) and the mask ``[..., N, N]`` (j active, j != i)."""
    rel_p = inp.pos[..., None, :, :] - inp.pos[..., :, None, :]
    rel_v = inp.vel[..., None, :, :] - inp.vel[..., :, None, :]
    n = inp.pos.shape[-2]
    own = lambda x: jnp.broadcast_to(x[..., None, :, :], rel_p.shape)
    feats = jnp.concatenate([rel_p, rel_v, own(inp.goal - inp.pos), own(action)], axis=-1)
    act = inp.active
    mask = act[..., :, None] & act[..., None, :] & ~jnp.eye(n, dtype=bool)
    return feats * mask[..., None], mask


class KNNCritic(nn.Module):
    """Robot i's Q from its observation, its action and the ``k`` nearest other active robots
    (ego-frame features, nearest first, masked slots zero): one MLP on the concatenation."""

    hidden: Sequence[int]
    k: int

    @nn.compact
    def __call__(self, inp: CriticInput, own_action: jax.Array, action: jax.Array) -> jax.Array:
        feats, mask = ego_neighbors(inp, action)  # [..., N, N, 8], [..., N, N]
        n = mask.shape[-1]
        kk = min(self.k, n - 1)
        parts = [inp.obs, own_action]
        if kk > 0:
            d2 = jnp.sum((inp.pos[..., None, :, :] - inp.pos[..., :, None, :]) ** 2, -1)
            _, idx = jax.lax.top_k(jnp.where(mask, -d2, -jnp.inf), kk)  # [..., N, kk]
            take = lambda x: jnp.take_along_axis(x, idx[..., None], axis=-2)
            slot = take(feats)
            m = jnp.take_along_axis(mask, idx, axis=-1)[..., None]
            slot = jnp.concatenate([slot * m, m.astype(slot.dtype)], axis=-1)  # [..., N, kk, 9]
            slot = jnp.pad(slot, [(0, 0)] * (slot.ndim - 2) + [(0, self.k - kk), (0, 0)])
            parts.append(slot.reshape(slot.shape[:-2] + (-1,)))
        return MLP(self.hidden, 1)(jnp.concatenate(parts, axis=-1))[..., 0]


class DeepSetsCritic(nn.Module):
    """Robot i's Q from its observation and action and a permutation-invariant pooling (masked
    mean and max) of an encoding of every other active robot's ego-frame features."""

    hidden: Sequence[int]
    embed: Sequence[int] = (64, 64)

    @nn.compact
    def __call__(self, inp: CriticInput, own_action: jax.Array, action: jax.Array) -> jax.Array:
        feats, mask = ego_neighbors(inp, action)
        e = MLP(self.embed[:-1], self.embed[-1])(feats)  # [..., N, N, E]
        e = nn.relu(e)
        m = mask[..., None]
        count = jnp.maximum(m.sum(-2), 1.0)
        mean = jnp.sum(e * m, -2) / count
        mx = jnp.max(jnp.where(m, e, 0.0), -2)  # relu output >= 0, so 0 is a neutral floor
        any_other = (m.sum(-2) > 0).astype(e.dtype)
        x = jnp.concatenate([inp.obs, own_action, mean, mx, any_other], axis=-1)
        return MLP(self.hidden, 1)(x)[..., 0]


class AttentionCritic(nn.Module):
    """MAAC's critic (Iqbal & Sha 2019, Sec. 3.2): ``Q_i = f(e_i, x_i)`` with ``e_i = g(o_i, a_i)``
    and ``x_i`` multi-head attention of ``e_i``'s query over the other active robots' encodings
    ``g(o_j, a_j)`` (keys, values), projections shared across robots. The neighbours' ego-frame
    state (``ego_neighbors``) joins their encoding so that the critic sees the true relative state.
    ``return_weights`` also returns the attention weights ``[..., heads, N, N]``."""

    hidden: Sequence[int]
    embed: int = 64
    heads: int = 4

    @nn.compact
    def __call__(
        self,
        inp: CriticInput,
        own_action: jax.Array,
        action: jax.Array,
        return_weights: bool = False,
    ):
        feats, mask = ego_neighbors(inp, action)  # [..., N, N, 8]
        enc = nn.Dense(self.embed, name="encoder")
        e_self = nn.relu(enc(jnp.concatenate([inp.obs, own_action], -1)))  # [..., N, E]
        e_other = nn.relu(enc(jnp.concatenate([inp.obs, action], -1)))  # [..., N, E]
        nb = nn.relu(nn.Dense(self.embed, name="neighbor_state")(feats))  # [..., N, N, E]
        kv_in = e_other[..., None, :, :] + nb  # robot j as seen from robot i
        d = self.embed // self.heads
        q = nn.Dense(self.embed, use_bias=False, name="query")(e_self)
        k = nn.Dense(self.embed, use_bias=False, name="key")(kv_in)
        v = nn.relu(nn.Dense(self.embed, name="value")(kv_in))
        split = lambda x: x.reshape(x.shape[:-1] + (self.heads, d))
        q, k, v = split(q), split(k), split(v)  # [..., N, H, d], [..., N, N, H, d]
        logits = jnp.einsum("...ihd,...ijhd->...hij", q, k) / jnp.sqrt(d)
        m = mask[..., None, :, :]  # [..., 1, N, N]
        logits = jnp.where(m, logits, -1e9)
        w = jax.nn.softmax(logits, axis=-1) * m  # rows without others: all zero
        x = jnp.einsum("...hij,...ijhd->...ihd", w, v).reshape(e_self.shape)
        out = MLP(self.hidden, 1)(jnp.concatenate([e_self, x], -1))[..., 0]
        return (out, w) if return_weights else out


class GlobalCritic(nn.Module):
    """One Q network on Eq. (12)'s global state, every observation and the joint action of a
    fixed-size team: ``[..., heads]``. The first layer reads the concatenation, so the joint action
    enters linearly before the non-linearities (the usual centralized-critic form)."""

    hidden: Sequence[int]
    heads: int
    velocities: bool = False

    @nn.compact
    def __call__(self, inp: CriticInput, action: jax.Array) -> jax.Array:
        m = inp.active[..., None]
        flat = lambda x: jnp.where(m, x, 0.0).reshape(x.shape[:-2] + (-1,))
        parts = [flat(inp.pos), flat(inp.goal)]
        if self.velocities:
            parts.append(flat(inp.vel))
        parts += [flat(inp.obs), flat(action)]
        return MLP(self.hidden, self.heads)(jnp.concatenate(parts, axis=-1))


class Critics:
    """``heads`` independent critics of one kind (twins: 2), parameters stacked on axis 0.

    ``q(params, inp, action)`` -> ``[heads, B, N]``: every robot's Q of the joint action.
    ``q_own(params, inp, stored, fresh)`` -> ``[heads, B, N]``: robot i's Q when robot i alone
    plays ``fresh[..., i]`` and the others their ``stored`` actions (Eq. (9)'s joint action).
    """

    def __init__(
        self,
        kind: str,
        hidden: Sequence[int],
        num_robots: int,
        heads: int = 2,
        knn: int = 5,
        attention_heads: int = 4,
        embed: int = 64,
        global_velocities: bool = False,
    ):
        if kind not in CRITICS:
            raise ValueError(f"critic must be one of {CRITICS}, got {kind!r}")
        self.kind = kind
        self.heads = heads
        self.num_robots = num_robots
        self.local = kind in LOCAL_CRITICS
        hidden = tuple(int(w) for w in hidden)
        if kind == "knn":
            self.net = KNNCritic(hidden, knn)
        elif kind == "deepsets":
            self.net = DeepSetsCritic(hidden, (embed, embed))
        elif kind == "attention":
            self.net = AttentionCritic(hidden, embed, attention_heads)
        else:
            out = num_robots if kind == "per_robot" else 1
            self.net = GlobalCritic(hidden, out, global_velocities)

    def init(self, key: jax.Array, obs_dim: int) -> Any:
        n = self.num_robots
        z = jnp.zeros((n, 2))
        inp = CriticInput(jnp.zeros((n, obs_dim)), z, z, z, jnp.ones((n,), bool))
        args = (inp, z, z) if self.local else (inp, z)
        return jax.vmap(lambda k: self.net.init(k, *args))(jax.random.split(key, self.heads))

    def _apply(self, params: Any, *args) -> jax.Array:
        return jax.vmap(lambda p: self.net.apply(p, *args))(params)

    def _global(self, params: Any, inp: CriticInput, action: jax.Array) -> jax.Array:
        q = self._apply(params, inp, action)  # [H, ..., heads_out]
        if self.kind == "team":
            return jnp.broadcast_to(q, q.shape[:-1] + (self.num_robots,))
        return q

    def q(self, params: Any, inp: CriticInput, action: jax.Array) -> jax.Array:
        if self.local:
            return self._apply(params, inp, action, action)
        return self._global(params, inp, action)

    def q_own(
        self, params: Any, inp: CriticInput, stored: jax.Array, fresh: jax.Array
    ) -> jax.Array:
        if self.local:  # robot i's own action enters its own Q only through ``own_action``
            return self._apply(params, inp, fresh, stored)
        n = stored.shape[-2]
        cols = []
        for i in range(n):  # global critics read the joint action: one pass per robot
            joint = stored.at[..., i, :].set(fresh[..., i, :])
            cols.append(self._global(params, inp, joint)[..., i])
        return jnp.stack(cols, axis=-1)

    def attention_weights(self, params: Any, inp: CriticInput, action: jax.Array) -> jax.Array:
        """``attention`` critics: the weights ``[heads, ..., attention_heads, N, N]``."""
        if self.kind != "attention":
            raise ValueError("attention_weights needs critic='attention'")
        return jax.vmap(lambda p: self.net.apply(p, inp, action, action, return_weights=True)[1])(
            params
        )
