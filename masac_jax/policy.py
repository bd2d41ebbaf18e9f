"""Trained decentralized policies: ``Policy.act``, the shipped policy and loading from runs.

A ``Policy`` holds only actor parameters (small) and the observation options it was trained with.
Robot i of any team size runs actor ``i mod num_actors`` on its own local observation, so a
3-robot policy serves 6 or 12 robots unchanged.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import EnvParams, EnvState, obs_dim
from masac_jax.networks import Actor, squashed_gaussian

__all__ = ["Policy", "PRETRAINED_DIR", "load_policy", "load_pretrained"]

PRETRAINED_DIR = Path(__file__).parent / "pretrained"
# EnvParams fields that change what a robot observes; a policy fixes them.
OBS_FIELDS = (
    "num_neighbors",
    "index_slots",
    "observe_neighbor_velocity",
    "sensing_radius",
    "safe_distance",
)


def _flatten(tree: Any, prefix: str = "") -> dict[str, np.ndarray]:
    out = {}
    for k, v in tree.items():
        if isinstance(v, dict):
            out.update(_flatten(v, f"{prefix}{k}/"))
        else:
            out[f"{prefix}{k}"] = np.asarray(v)
    return out


def _unflatten(flat: dict[str, np.ndarray]) -> dict:
    tree: dict = {}
    for path, v in flat.items():
        node = tree
        *parents, leaf = path.split("/")
        for p in parents:
            node = node.setdefault(p, {})
        node[leaf] = jnp.asarray(v)
    return tree


class Policy:
    """``act(obs, key=None)`` maps ``[..., n_robots, obs_dim]`` to ``[..., n_robots, 2]``.

    Deterministic (``tanh`` of the mean, Eq. (10) with eps = 0) when ``key`` is None, sampled
    otherwise. ``obs_params`` are the EnvParams observation fields the policy was trained with.
    """

    def __init__(
        self,
        actor_params: Any,
        actor_hidden,
        obs_params: dict[str, Any],
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        info: dict[str, Any] | None = None,
    ):
        self.actor_params = jax.tree.map(jnp.asarray, actor_params)  # leaves [A, ...]
        self.actor_hidden = tuple(int(w) for w in actor_hidden)
        self.obs_params = dict(obs_params)
        self.log_std_min, self.log_std_max = float(log_std_min), float(log_std_max)
        self.actor = Actor(self.actor_hidden, 2, self.log_std_min, self.log_std_max)
        self.num_actors = int(jax.tree.leaves(self.actor_params)[0].shape[0])
        self.obs_dim = obs_dim(self.env_params(1))
        self.info = dict(info or {})

    def env_params(self, num_robots: int, **overrides: Any) -> EnvParams:
        """EnvParams for ``num_robots`` robots producing the observations this policy reads."""
        return EnvParams(num_robots=num_robots, **{**self.obs_params, **overrides})

    def _dist(self, obs: jax.Array):
        obs = jnp.asarray(obs, jnp.float32)
        if obs.ndim < 2 or obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"obs must have shape [..., n_robots, obs_dim={self.obs_dim}], "
                f"got {list(obs.shape)}"
            )
        n = obs.shape[-2]
        idx = jnp.arange(n) % self.num_actors
        params = jax.tree.map(lambda p: p[idx], self.actor_params)
        obs_r = jnp.moveaxis(obs, -2, 0)  # [N, ..., d]
        mean, log_std = jax.vmap(self.actor.apply)(params, obs_r)
        return jnp.moveaxis(mean, 0, -2), jnp.moveaxis(log_std, 0, -2)

    def act(self, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        mean, log_std = self._dist(obs)
        if key is None:
            return jnp.tanh(mean)
        return squashed_gaussian(mean, log_std).sample(seed=key)

    def controller(self, key: jax.Array, obs: jax.Array, state: EnvState) -> jax.Array:
        """Evaluation controller: deterministic action from local observations only."""
        del key, state
        return self.act(obs)

    # ------------------------------------------------------------------ files
    def save(self, directory: str | Path) -> Path:
        directory = Path(directory)
        directory.mkdir(parents=True, exist_ok=True)
        np.savez(directory / "actor_params.npz", **_flatten(self.actor_params))
        meta = {
            "actor_hidden": list(self.actor_hidden),
            "obs_params": self.obs_params,
            "log_std_min": self.log_std_min,
            "log_std_max": self.log_std_max,
            "num_actors": self.num_actors,
            "obs_dim": self.obs_dim,
            "info": self.info,
        }
        (directory / "policy.json").write_text(json.dumps(meta, indent=2))
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> Policy:
        directory = Path(directory)
        if not (directory / "policy.json").exists():
            raise FileNotFoundError(f"no policy.json in {directory}")
        meta = json.loads((directory / "policy.json").read_text())
        with np.load(directory / "actor_params.npz") as f:
            params = _unflatten({k: f[k] for k in f.files})
        return cls(
            params,
            meta["actor_hidden"],
            meta["obs_params"],
            meta["log_std_min"],
            meta["log_std_max"],
            meta.get("info"),
        )

    @classmethod
    def from_config(cls, actor_params: Any, config: Any, info: dict | None = None) -> Policy:
        obs_params = {f: getattr(config.env, f) for f in OBS_FIELDS}
        return cls(
            actor_params,
            config.actor_hidden,
            obs_params,
            config.log_std_min,
            config.log_std_max,
            info,
        )


def load_pretrained() -> Policy:
    """The policy shipped with the package (trained with the ``cpu`` preset; see its eval.json)."""
    return Policy.load(PRETRAINED_DIR)


def load_policy(run_dir: str | Path, seed: int | None = None, step: int | None = None) -> Policy:
    """The actor of ``seed`` (default: the best by evaluation) from a training run directory.

    Restores the newest readable checkpoint (or ``step``) of ``run_dir/checkpoints``.
    """
    from masac_jax.checkpoint import Checkpointer
    from masac_jax.config import config_from_dict
    from masac_jax.train import make_train

    run_dir = Path(run_dir)
    if not (run_dir / "config.json").exists():
        raise FileNotFoundError(f"{run_dir} is not a training run directory (no config.json)")
    meta = json.loads((run_dir / "config.json").read_text())
    ck = Checkpointer(run_dir / "checkpoints")
    if not ck.steps():
        ck.close()
        raise FileNotFoundError(
            f"{run_dir} has no checkpoints (looked in {run_dir / 'checkpoints'})"
        )
    config = config_from_dict(meta["config"])
    seeds = int(meta["num_seeds"])
    if seed is None:
        ev = run_dir / "eval.json"
        seed = int(json.loads(ev.read_text())["best_seed"]) if ev.exists() else 0
    if not 0 <= seed < seeds:
        raise ValueError(f"seed must be in [0, {seeds}), got {seed}")
    trainer = make_train(config)
    keys = jnp.zeros((seeds, 2), jnp.uint32)
    hp = jax.tree.map(lambda v: jnp.full((seeds,), v), config.default_hparams())
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys, hp)
    restored = ck.restore(abstract, meta, step)
    ck.close()
    if restored is None:
        raise FileNotFoundError(f"no readable checkpoint in {run_dir / 'checkpoints'}")
    s, state = restored
    actor = jax.tree.map(lambda x: x[seed], trainer.algorithm.actor_params(state.algo))
    info = {"run_dir": str(run_dir), "seed": seed, "chunk": s}
    return Policy.from_config(actor, config, info)
