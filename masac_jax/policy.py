"""Trained decentralized policies: ``Policy.act``, the shipped policies and loading from runs.

A ``Policy`` holds only actor parameters (small), the actor kind (tanh-Gaussian or deterministic)
and the world fields it was trained with: the observation fields (what a robot sees) and the
dynamics fields (what its actions do). Robot i of any team runs actor ``i mod num_actors`` on its
own local observation, so a policy serves any team size its observation allows.
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp
import numpy as np

from envs import EnvParams, EnvState, obs_dim
from masac_jax.config import ALGORITHM_NAMES
from masac_jax.networks import Actors

__all__ = [
    "DYNAMICS_FIELDS",
    "LEARNERS",
    "OBS_FIELDS",
    "PRETRAINED",
    "PRETRAINED_DIR",
    "Policy",
    "average_policies",
    "load_policies",
    "load_policy",
    "load_pretrained",
    "pretrained_dir",
]

PRETRAINED_DIR = Path(__file__).parent / "pretrained"
LEARNERS = ALGORITHM_NAMES
"""Learners a policy can be shipped for."""


def pretrained_dir(name: str) -> Path:
    """Where learner ``name``'s shipped policy lives: ``pretrained/`` for MASAC (the default
    policy), ``pretrained/NAME/`` for the baselines."""
    return PRETRAINED_DIR if name == "masac" else PRETRAINED_DIR / name


PRETRAINED = tuple(n for n in LEARNERS if (pretrained_dir(n) / "policy.json").is_file())
"""Learners with a shipped policy in this installation (``load_pretrained(name)``)."""
OBS_FIELDS = (
    "obs_mode",
    "num_neighbors",
    "index_slots",
    "observe_neighbor_velocity",
    "observe_neighbor_gap",
    "sensing_radius",
    "goal_obs_clip",
    "safe_distance",
    "observe_time_left",
    "time_left_horizon",
)
"""EnvParams fields that change what a robot observes; a policy fixes them."""
DYNAMICS_FIELDS = ("dt", "damping", "max_accel", "max_speed")
"""EnvParams fields that change what an action does; a policy is checked against them."""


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

    Deterministic (``tanh`` of the mean, Eq. (10) with eps = 0, times ``action_range`` and
    clipped to the bound, or of a deterministic actor's output) when ``key`` is None; sampled
    otherwise (tanh-Gaussian actors only).
    ``env_fields`` are the EnvParams observation and dynamics fields the policy was trained with.
    """

    def __init__(
        self,
        actor_params: Any,
        actor_hidden,
        env_fields: dict[str, Any],
        kind: str = "gaussian",
        log_std_min: float = -5.0,
        log_std_max: float = 2.0,
        info: dict[str, Any] | None = None,
        action_range: float = 1.0,
    ):
        self.actor_params = jax.tree.map(jnp.asarray, actor_params)  # leaves [A, ...]
        num_actors = int(jax.tree.leaves(self.actor_params)[0].shape[0])
        self.actors = Actors(kind, actor_hidden, num_actors, log_std_min, log_std_max, action_range)
        self.kind = kind
        self.actor_hidden = self.actors.hidden
        self.num_actors = num_actors
        self.env_fields = dict(env_fields)
        unknown = set(self.env_fields) - set(OBS_FIELDS) - set(DYNAMICS_FIELDS)
        if unknown:
            raise ValueError(f"env_fields has unknown EnvParams fields {sorted(unknown)}")
        self.obs_dim = obs_dim(self.env_params(1))
        self.info = dict(info or {})

    def with_params(self, actor_params: Any) -> Policy:
        """The same policy (kind, widths, fields, info) with other actor parameters (e.g. traced
        ones, to ``vmap`` over the seeds of a run)."""
        out = object.__new__(Policy)
        out.__dict__.update(self.__dict__)
        out.actor_params = actor_params
        return out

    @property
    def obs_params(self) -> dict[str, Any]:
        return {k: v for k, v in self.env_fields.items() if k in OBS_FIELDS}

    def env_params(self, num_robots: int, **overrides: Any) -> EnvParams:
        """EnvParams for ``num_robots`` robots with this policy's observation and dynamics.

        ``overrides`` may set any other field (arena, episode length, reward); overriding an
        observation field or a dynamics field with a value other than the trained one raises
        ``ValueError`` naming it (the policy would read or act in another world)."""
        for name, value in overrides.items():
            if name in self.env_fields and value != self.env_fields[name]:
                kind = "observation" if name in OBS_FIELDS else "dynamics"
                raise ValueError(
                    f"this policy was trained with {name}={self.env_fields[name]!r} ({kind} "
                    f"field); it cannot run with {name}={value!r}"
                )
        return EnvParams(num_robots=num_robots, **{**overrides, **self.env_fields})

    def check_params(self, params: EnvParams) -> None:
        """``ValueError`` naming the first observation or dynamics field of ``params`` that
        differs from the policy's."""
        for name, value in self.env_fields.items():
            if getattr(params, name) != value:
                raise ValueError(
                    f"EnvParams.{name}={getattr(params, name)!r} differs from this policy's "
                    f"{name}={value!r}"
                )

    def act(self, obs: jax.Array, key: jax.Array | None = None) -> jax.Array:
        obs = jnp.asarray(obs, jnp.float32)
        if obs.ndim < 2 or obs.shape[-1] != self.obs_dim:
            raise ValueError(
                f"obs must have shape [..., n_robots, obs_dim={self.obs_dim}], "
                f"got {list(obs.shape)}"
            )
        if key is None:
            return self.actors.deterministic(self.actor_params, obs)
        if self.kind != "gaussian":
            raise ValueError("a deterministic policy has no sampled actions; pass key=None")
        return self.actors.sample(self.actor_params, obs, key)[0]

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
            "kind": self.kind,
            "actor_hidden": list(self.actor_hidden),
            "env_fields": self.env_fields,
            "log_std_min": self.actors.log_std_min,
            "log_std_max": self.actors.log_std_max,
            "action_range": self.actors.action_range,
            "num_actors": self.num_actors,
            "obs_dim": self.obs_dim,
            "info": self.info,
        }
        (directory / "policy.json").write_text(json.dumps(meta, indent=2))
        return directory

    @classmethod
    def load(cls, directory: str | Path) -> Policy:
        """Reads ``policy.json`` and ``actor_params.npz``; a missing, corrupt or truncated file
        raises ``ValueError`` (``FileNotFoundError`` if absent) naming it."""
        directory = Path(directory)
        meta_path, params_path = directory / "policy.json", directory / "actor_params.npz"
        for path in (meta_path, params_path):
            if not path.exists():
                raise FileNotFoundError(f"no {path.name} in {directory}")
        try:
            meta = json.loads(meta_path.read_text())
            if "env_fields" in meta:
                fields = meta["env_fields"]
            else:  # policies saved before the relative observation: Eq. (11)'s layout
                fields = {"obs_mode": "paper", **meta["obs_params"]}
            hidden, kind = meta["actor_hidden"], meta.get("kind", "gaussian")
            std = (meta["log_std_min"], meta["log_std_max"])
        except (ValueError, KeyError, TypeError) as err:
            raise ValueError(f"{meta_path} is not a valid policy file: {err!r}") from None
        try:
            with np.load(params_path) as f:
                params = _unflatten({k: f[k] for k in f.files})
        except Exception as err:  # zipfile/pickle/OS errors of a truncated or corrupt file
            raise ValueError(f"{params_path} is corrupt or truncated: {err!r}") from None
        widen = meta.get("action_range", 1.0)  # absent in policies saved before it existed
        if not isinstance(widen, (int, float)) or isinstance(widen, bool):
            raise ValueError(f"{meta_path}: action_range must be a number, got {widen!r}")
        policy = cls(params, hidden, fields, kind, *std, info=meta.get("info"), action_range=widen)
        if "obs_dim" in meta and meta["obs_dim"] != policy.obs_dim:
            raise ValueError(
                f"{meta_path}: obs_dim {meta['obs_dim']} does not match its fields "
                f"({policy.obs_dim})"
            )
        return policy

    @classmethod
    def from_config(
        cls, actor_params: Any, config: Any, kind: str, info: dict | None = None
    ) -> Policy:
        fields = {f: getattr(config.env, f) for f in OBS_FIELDS + DYNAMICS_FIELDS}
        return cls(
            actor_params,
            config.actor_hidden,
            fields,
            kind,
            config.log_std_min,
            config.log_std_max,
            info,
            config.action_range,
        )


def average_policies(policies: list[Policy]) -> Policy:
    """One policy whose actor parameters are the element-wise mean of ``policies``' (the same
    kind, widths, world fields and number of actors), such as one seed's policies at several
    checkpoints of its run: a post-hoc average of its late policies, as
    ``TrainConfig.actor_average`` keeps during training. The first policy's ``info`` is kept,
    with ``averaged`` set to the count."""
    if not policies:
        raise ValueError("policies must hold at least one Policy, got none")
    first = policies[0]
    for i, pol in enumerate(policies[1:], 1):
        same = (pol.kind, pol.actor_hidden, pol.num_actors, pol.env_fields)
        if same != (first.kind, first.actor_hidden, first.num_actors, first.env_fields):
            raise ValueError(
                f"policies[{i}] differs from policies[0] in kind, widths, actors or world fields; "
                "only policies of one architecture and world can be averaged"
            )
    mean = jax.tree.map(lambda *xs: jnp.mean(jnp.stack(xs), 0), *[p.actor_params for p in policies])
    out = first.with_params(mean)
    out.info = {**first.info, "averaged": len(policies)}
    return out


def load_pretrained(name: str = "masac") -> Policy:
    """The policy shipped with the package for learner ``name`` (see its ``eval.json``).

    Raises ``ValueError`` for a name outside ``LEARNERS`` and ``FileNotFoundError``, with the
    commands that make one, for a learner without a shipped policy."""
    if name not in LEARNERS:
        raise ValueError(f"unknown learner {name!r}; valid: {list(LEARNERS)}")
    directory = pretrained_dir(name)
    if not (directory / "policy.json").is_file():
        raise FileNotFoundError(
            f"no shipped {name} policy in {directory} (shipped: {list(PRETRAINED)}); train and "
            f"export one: `python -m experiments.train --algo {name} --seeds 3 --out runs/{name}` "
            f"then `python -m experiments.export_policy runs/{name} --out {directory}`"
        )
    return Policy.load(directory)


def load_policy(run_dir: str | Path, seed: int | None = None, step: int | None = None) -> Policy:
    """The actor of ``seed`` (default: the best by validation) from a training run directory.

    Restores the newest readable checkpoint (or ``step``) of ``run_dir/checkpoints``.
    """
    run_dir = Path(run_dir)
    if seed is None and (run_dir / "config.json").exists():
        ev = run_dir / "eval.json"
        seed = int(json.loads(ev.read_text())["best_seed"]) if ev.exists() else 0
    return load_policies(run_dir, step, seeds=None if seed is None else (seed,))[0]


def load_policies(
    run_dir: str | Path, step: int | None = None, seeds: tuple[int, ...] | None = None
) -> list[Policy]:
    """The actors of ``seeds`` (default: every seed) of a training run directory, from one
    restore of its newest readable checkpoint (or ``step``)."""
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
    num = int(meta["num_seeds"])
    seeds = tuple(range(num)) if seeds is None else tuple(seeds)
    for seed in seeds:
        if not 0 <= seed < num:
            ck.close()
            raise ValueError(f"seed must be in [0, {num}), got {seed}")
    trainer = make_train(config)
    keys = jnp.zeros((num, 2), jnp.uint32)
    hp = jax.tree.map(lambda v: jnp.full((num,), v), config.default_hparams())
    abstract = jax.eval_shape(jax.vmap(trainer.init), keys, hp)
    restored = ck.restore(abstract, meta, step)
    ck.close()
    if restored is None:
        raise FileNotFoundError(f"no readable checkpoint in {run_dir / 'checkpoints'}")
    s, state = restored
    actors = trainer.policy_params(state)
    kind = trainer.algorithm.actors.kind
    return [
        Policy.from_config(
            jax.tree.map(lambda x, seed=seed: x[seed], actors),
            config,
            kind,
            {"run_dir": str(run_dir), "seed": seed, "chunk": s, "algorithm": config.algorithm},
        )
        for seed in seeds
    ]
