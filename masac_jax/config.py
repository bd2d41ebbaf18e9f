"""Training configuration: a frozen, typed dataclass (static) and traced hyper-parameters.

``TrainConfig`` fixes shapes and the program (static under ``jit``); ``HParams`` holds the numbers
that may be traced, so one compiled program can be ``vmap``-ed over seeds *and* over, e.g.,
``alpha_init`` (the alpha-init ablation).
"""

from __future__ import annotations

import dataclasses
import json
import math
from dataclasses import dataclass, field
from typing import Any, Literal

import jax.numpy as jnp
from flax import struct

from envs import EnvParams, obs_dim, validate_params

__all__ = [
    "ALGORITHM_NAMES",
    "HParams",
    "PRESETS",
    "TrainConfig",
    "canonical_config_dict",
    "config_from_dict",
    "config_to_dict",
]

ALGORITHM_NAMES = ("masac", "maddpg", "matd3", "maac")
"""Learners ``masac_jax.algos`` provides (``TrainConfig.algorithm``)."""


@struct.dataclass
class HParams:
    """Traced hyper-parameters (each a scalar array, so they can be batched)."""

    alpha_init: jnp.ndarray
    """Initial entropy temperature of every robot, Eq. (14) (paper, Table II: 0.01)."""
    lr_actor: jnp.ndarray
    """Adam step size of the actors."""
    lr_critic: jnp.ndarray
    """Adam step size of the twin critic."""
    lr_alpha: jnp.ndarray
    """Adam step size of the log-temperatures."""
    gamma: jnp.ndarray
    """Discount factor of Eq. (6)."""
    reward_scale: float | jnp.ndarray
    """Rewards are multiplied by this before the TD target (the paper's "reward scaling")."""
    collision_value: jnp.ndarray
    """The value in place of a colliding robot's bootstrap (``TrainConfig.collision_value``);
    the trainer ramps it in over ``TrainConfig.collision_value_env_steps``."""
    collision_forfeit: jnp.ndarray
    """Share of the next state's value a colliding robot's target loses on top of its bootstrap
    (``TrainConfig.collision_forfeit``)."""
    env: EnvParams
    """The world the learner trains in; its non-static fields (reward weights, radii, ...) may be
    traced too, e.g. to sweep the collision penalty in one program. Evaluation always uses
    ``TrainConfig.env``."""


@dataclass(frozen=True)
class TrainConfig:
    """Everything that defines a training program; every field is a flag of experiments.train."""

    env: EnvParams = field(default_factory=EnvParams)
    """The world (team size, reward weights, observation options)."""
    num_envs: int = 16
    """Parallel worlds per seed, stepped together."""
    total_env_steps: int = 400_000
    """Per seed, counted as world-steps (``num_envs`` per vectorized step)."""
    warmup_env_steps: int = 10_000
    """World-steps of uniform random actions before learning starts (paper: 1e3 episodes)."""
    steps_per_iter: int = 1
    """Vectorized env steps between two bursts of updates."""
    updates_per_iter: int = 1
    """Gradient updates per burst (paper: 50 steps, then 50 updates = "update frequency 50")."""
    iters_per_chunk: int = 500
    """Iterations fused into one jitted ``lax.scan``; logs, evals, checkpoints run in between."""
    buffer_size: int = 200_000
    """Replay capacity in transitions (rounded up to a multiple of ``num_envs``)."""
    batch_size: int = 256
    """Mini-batch of joint transitions per update."""
    actor_hidden: tuple[int, ...] = (500, 128)
    """Hidden widths of each decentralized actor (paper: [500, 128])."""
    critic_hidden: tuple[int, ...] = (1024, 512, 300)
    """Hidden widths of each of the twin centralized critics (paper: [1024, 512, 300])."""
    algorithm: Literal["masac", "maddpg", "matd3", "maac"] = "masac"
    """The learner (``masac_jax.algos.ALGORITHMS``): ``masac`` (the paper's), ``maddpg``,
    ``matd3`` or ``maac``."""
    critic: Literal["knn", "deepsets", "attention", "per_robot", "team"] = "knn"
    """Centralized critic (``masac_jax.networks``). Local, any team size: ``knn`` (robot i's
    observation and action plus the ``critic_neighbors`` nearest other robots' ego-frame state
    and actions), ``deepsets`` (a pooled encoding of all other robots), ``attention`` (MAAC's).
    Global, fixed team (``min_team_size`` 0): ``per_robot`` (one Q head per robot on Eq. (12)'s
    global state, every observation and the joint action; Algorithm 1's theta_i) and ``team``
    (one Q of the summed reward and summed entropy bonus)."""
    critic_neighbors: int = 5
    """k of the ``knn`` critic (the critic sees this many nearest robots, at any distance)."""
    critic_embed: int = 64
    """Encoding width of the ``deepsets`` and ``attention`` critics."""
    attention_heads: int = 4
    """Attention heads of the ``attention`` critic (MAAC: 4)."""
    share_actor_params: bool = True
    """One actor network for all robots (any team size) instead of one per robot slot."""
    actor_delay: int = 1
    """MASAC: actor and temperature update every ``actor_delay`` critic updates (paper: 1)."""
    explore_noise: float = 0.3
    """MADDPG, MATD3: std of the Gaussian noise added to the deterministic action (then clipped
    to [-1, 1]) at the start of learning; it decays linearly to ``explore_noise_final`` over the
    training budget (our choice; MATD3's paper uses 0.1 throughout)."""
    explore_noise_final: float = 0.05
    """MADDPG, MATD3: exploration noise std at the end of the budget."""
    target_noise: float = 0.2
    """MATD3: std of the smoothing noise on the target actions (TD3's 0.2)."""
    target_noise_clip: float = 0.5
    """MATD3: the smoothing noise is clipped to ``+-target_noise_clip`` (TD3's 0.5)."""
    policy_delay: int = 2
    """MATD3: actors and all targets update every ``policy_delay`` critic updates (TD3's 2)."""
    maac_action_samples: int = 8
    """MAAC: own actions sampled to estimate the counterfactual baseline
    ``b_i = E_{a_i ~ pi_i} Q_i(o, (a_i, a_-i))`` (an expectation over the discrete actions in the
    original; sampled here for continuous actions)."""
    maac_policy_grad_clip: float = 0.5
    """MAAC: global-norm clip of the actor gradient (the authors' 0.5)."""
    tau: float = 0.005
    """Polyak rate of the target critics (paper: 0.005)."""
    actor_average: float = 0.0
    """Polyak rate of an average of the actor's parameters, taken once per iteration after its
    updates (``Trainer.policy_params``). With a rate in ``(0, 1)`` the evaluations, the policies
    read from checkpoints and the exported policy are this average rather than the learner's
    latest actor, which smooths the deterministic policy's swings from one checkpoint to the next
    (0.001: about the last 1000 iterations). 0 keeps no average: the latest actor, the paper's
    reading. In ``[0, 1)``; our addition."""
    target_entropy: float | None = None
    """Target entropy per robot, Eq. (14); ``None`` means ``-dim(A) = -2``."""
    log_std_min: float = -5.0
    """Lower clip of the actor's log standard deviation."""
    log_std_max: float = 2.0
    """Upper clip of the actor's log standard deviation."""
    action_range: float = 1.0
    """MASAC's actions are ``clip(action_range * tanh(u), -1, 1)`` (our addition; 1 is Eq. (10),
    where the world's bound is reached only as the mean goes to infinity, so a deterministic
    policy cruises below the world's top speed); the log-probability is that of the action before
    the clip. ``>= 1``; other learners need 1."""
    alpha_init: float = 0.01
    """Default of ``HParams.alpha_init`` (paper: 0.01)."""
    lr_actor: float = 1e-3
    """Default of ``HParams.lr_actor`` (paper: 1e-3)."""
    lr_critic: float = 1e-3
    """Default of ``HParams.lr_critic`` (paper: 1e-3)."""
    lr_alpha: float = 1e-3
    """Default of ``HParams.lr_alpha`` (paper: not given)."""
    lr_final_fraction: float = 1.0
    """The actors' and critics' learning rates fall linearly over the run's ``total_updates``
    from their value to this fraction of it, and stay there (``algos.common.lr_factor``; 1: a
    constant rate, the paper's reading; our addition). The temperature's rate stays constant.
    In ``(0, 1]``. A resume with a longer ``total_env_steps`` lays the schedule over the new
    length, so the rate rises back to where the longer schedule has it."""
    lr_decay_from_env_steps: int = 0
    """World-step from which the fall of ``lr_final_fraction`` begins: the rates stay at their
    value until then and fall linearly to the final fraction at the run's end (0: over the
    whole run). A cool-down stage that a resume may add to a run of constant rates
    (``checkpoint.later_stage_fields``). Below ``total_env_steps`` when the rates fall; our
    addition."""
    gamma: float = 0.99
    """Default of ``HParams.gamma`` (paper: not given)."""
    reward_scale: float = 1.0
    """Default of ``HParams.reward_scale`` (paper: "reward scaling", value not given)."""
    collision_terminal: bool = False
    """A robot's collision ends its TD target's bootstrap (``algos.common.bootstrap_mask``): the
    value of a colliding step is its reward alone, so a collision also forfeits the goal reward
    still to come; the robot drives on in the world (our addition; the paper bootstraps through
    collisions). With the ``team`` critic, any robot's collision ends the team's bootstrap."""
    collision_value: float = 0.0
    """Default of ``HParams.collision_value``: with ``collision_terminal``, the value that stands
    in for a colliding robot's bootstrap, in reward units (times ``reward_scale``;
    ``algos.common.bootstrapped_value``): its TD target is ``r + gamma * collision_value``. 0: the
    collision step's reward alone. A negative value such as ``-goal_reward / (1 - gamma)`` keeps
    a collision's forfeit at the infinite-horizon goal value when ``time_limit_terminal`` would
    otherwise bound it by the steps left. Our addition; needs ``collision_terminal``."""
    collision_forfeit: float = 0.0
    """Default of ``HParams.collision_forfeit``: with ``collision_terminal``, a colliding robot's
    TD target is ``r - gamma * collision_forfeit * max(V(s'), 0)`` (plus the fixed
    ``collision_value``; ``algos.common.bootstrapped_value``), so a collision forfeits ``1 +
    collision_forfeit`` times the next state's value rather than once. The forfeit grows with
    the robots' competence, as ending the bootstrap's does, where a fixed value or a heavier
    penalty weighs from the first step. ``>= 0``; our addition; needs ``collision_terminal``."""
    collision_value_env_steps: int = 0
    """Over the first this many world-steps the collision value moves linearly from 0 to
    ``HParams.collision_value`` (0: the full value from the start), so that robots first learn
    to reach their goals."""
    time_limit_terminal: bool = False
    """The time limit ends the TD target's bootstrap, as a true terminal does (the replay stores
    ``terminated | truncated``). Only with ``env.observe_time_left``, where the steps left are
    part of what the robots see and so of the state the critic values; without it a truncation
    bootstraps (gymnax's convention, the paper's reading). Our addition."""
    grad_clip: float = 0.0
    """Global-norm gradient clip for all networks (0: off)."""
    curriculum_env_steps: int = 0
    """Penalty curriculum: over the first this many world-steps the collision and margin weights
    of Eq. (13) move linearly from ``env``'s to the ``final_*`` values (0: no curriculum). Robots
    first learn to reach their goals under mild penalties, then to keep apart."""
    final_collision_penalty: float = -2.0
    """``EnvParams.collision_penalty`` at the end of the curriculum."""
    final_margin_penalty: float = -0.2
    """``EnvParams.margin_penalty`` at the end of the curriculum."""
    final_margin_slope: float = 1.0
    """``EnvParams.margin_slope`` at the end of the curriculum."""
    lane_from_env_steps: int = 0
    """World-steps before the lane scenes of ``env.lane_fraction`` begin: until then every
    training scene is drawn as with ``lane_fraction = 0`` (0: from the start). Lets a run add the
    fixed scenes' layouts to training once the robots can reach their goals."""
    eval_episodes: int = 200
    """Validation scenes per case and evaluation (keys disjoint from training and from the test
    scenes that results are reported on)."""
    eval_cases: tuple[str, ...] = ("random3", "random6")
    """Validation cases (``masac_jax.evaluate.CASES``) that pick the checkpoint: score = mean over
    the cases of success minus the share of episodes with a collision."""
    eval_every_chunks: int = 4
    """Evaluate (and checkpoint) every this many chunks, and at the end."""
    seed: int = 0
    """Base seed; seed s of a multi-seed run trains with key ``PRNGKey(seed + s)``."""

    # ------------------------------------------------------------------ derived
    @property
    def num_robots(self) -> int:
        return self.env.num_robots

    @property
    def obs_dim(self) -> int:
        """Width of one robot's observation in ``env``."""
        return obs_dim(self.env)

    @property
    def env_steps_per_iter(self) -> int:
        return self.num_envs * self.steps_per_iter

    @property
    def num_iters(self) -> int:
        """Learning iterations after warm-up (rounded up to whole chunks)."""
        learn = max(0, self.total_env_steps - self.warmup_env_steps)
        iters = math.ceil(learn / self.env_steps_per_iter)
        return math.ceil(iters / self.iters_per_chunk) * self.iters_per_chunk

    @property
    def total_updates(self) -> int:
        """Gradient updates of the whole run (the length of the learning-rate schedule)."""
        return self.num_iters * self.updates_per_iter

    @property
    def num_chunks(self) -> int:
        return self.num_iters // self.iters_per_chunk

    @property
    def warmup_iters(self) -> int:
        return math.ceil(self.warmup_env_steps / self.env_steps_per_iter)

    @property
    def capacity(self) -> int:
        return math.ceil(self.buffer_size / self.num_envs) * self.num_envs

    @property
    def entropy_target(self) -> float:
        return -2.0 if self.target_entropy is None else float(self.target_entropy)

    def default_hparams(self) -> HParams:
        return HParams(
            alpha_init=jnp.float32(self.alpha_init),
            lr_actor=jnp.float32(self.lr_actor),
            lr_critic=jnp.float32(self.lr_critic),
            lr_alpha=jnp.float32(self.lr_alpha),
            gamma=jnp.float32(self.gamma),
            reward_scale=jnp.float32(self.reward_scale),
            collision_value=jnp.float32(self.collision_value),
            collision_forfeit=jnp.float32(self.collision_forfeit),
            env=self.env,
        )

    def validate(self) -> None:
        """Raises ``ValueError`` naming the field for any out-of-range value (before tracing)."""
        validate_params(self.env)
        positive = (
            "num_envs",
            "total_env_steps",
            "steps_per_iter",
            "updates_per_iter",
            "iters_per_chunk",
            "buffer_size",
            "batch_size",
            "actor_delay",
            "eval_episodes",
            "eval_every_chunks",
        )
        for name in positive:
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"TrainConfig.{name} must be an int >= 1, got {value!r}")
        stages = (
            "curriculum_env_steps",
            "collision_value_env_steps",
            "lane_from_env_steps",
            "lr_decay_from_env_steps",
        )
        for name in stages:
            steps = getattr(self, name)
            if not isinstance(steps, int) or isinstance(steps, bool) or steps < 0:
                raise ValueError(f"TrainConfig.{name} must be an int >= 0, got {steps!r}")
        for name in ("final_collision_penalty", "final_margin_penalty", "final_margin_slope"):
            if not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"TrainConfig.{name} must be finite, got {getattr(self, name)!r}")
        if not isinstance(self.warmup_env_steps, int) or self.warmup_env_steps < 0:
            raise ValueError(
                f"TrainConfig.warmup_env_steps must be an int >= 0, got {self.warmup_env_steps!r}"
            )
        if self.batch_size > self.capacity:
            raise ValueError(
                f"TrainConfig.batch_size={self.batch_size} exceeds the replay "
                f"capacity {self.capacity}"
            )
        if max(self.warmup_env_steps, self.env_steps_per_iter) < self.batch_size:
            raise ValueError(
                f"TrainConfig.warmup_env_steps={self.warmup_env_steps} must be >= batch_size="
                f"{self.batch_size} so the first update has a full mini-batch"
            )
        for name in ("actor_hidden", "critic_hidden"):
            widths = getattr(self, name)
            if not widths or any(int(w) < 1 for w in widths):
                raise ValueError(
                    f"TrainConfig.{name} must be non-empty positive widths, got {widths!r}"
                )
        from masac_jax.evaluate import CASES
        from masac_jax.networks import CRITICS, LOCAL_CRITICS

        if self.algorithm not in ALGORITHM_NAMES:
            raise ValueError(
                f"TrainConfig.algorithm must be one of {ALGORITHM_NAMES}, got {self.algorithm!r}"
            )
        if self.critic not in CRITICS:
            raise ValueError(f"TrainConfig.critic must be one of {CRITICS}, got {self.critic!r}")
        if self.time_limit_terminal and not self.env.observe_time_left:
            raise ValueError(
                "TrainConfig.time_limit_terminal=True needs env.observe_time_left=True: without "
                "the steps left in the observation the time limit is not part of the state"
            )
        for name in ("collision_value", "collision_forfeit"):
            if getattr(self, name) != 0.0 and not self.collision_terminal:
                raise ValueError(
                    f"TrainConfig.{name}={getattr(self, name)!r} needs collision_terminal=True: "
                    "only a colliding robot that stops bootstrapping takes it"
                )
        lo, hi = self.env.team_range
        if self.critic not in LOCAL_CRITICS and lo != hi:
            raise ValueError(
                f"TrainConfig.critic={self.critic!r} reads a fixed-size global state; with a "
                f"team-size range ({lo}..{hi}) use one of {LOCAL_CRITICS}"
            )
        if self.algorithm != "masac" and self.action_range != 1:
            raise ValueError(
                f"TrainConfig.action_range must be 1 for algorithm={self.algorithm!r} "
                f"(only MASAC's actors widen their range), got {self.action_range!r}"
            )
        if self.algorithm == "maac" and self.critic != "attention":
            raise ValueError("TrainConfig.critic must be 'attention' for algorithm='maac'")
        for name in ("critic_neighbors", "critic_embed", "attention_heads", "policy_delay"):
            value = getattr(self, name)
            if not isinstance(value, int) or isinstance(value, bool) or value < 1:
                raise ValueError(f"TrainConfig.{name} must be an int >= 1, got {value!r}")
        if not isinstance(self.maac_action_samples, int) or self.maac_action_samples < 2:
            raise ValueError(
                f"TrainConfig.maac_action_samples must be an int >= 2, "
                f"got {self.maac_action_samples!r}"
            )
        if self.critic_embed % self.attention_heads:
            raise ValueError(
                f"TrainConfig.critic_embed={self.critic_embed} must be a multiple of "
                f"attention_heads={self.attention_heads}"
            )
        if not self.eval_cases or any(c not in CASES for c in self.eval_cases):
            raise ValueError(
                f"TrainConfig.eval_cases must be a non-empty tuple of {sorted(CASES)}, "
                f"got {self.eval_cases!r}"
            )
        checks = {
            "tau": (0 < self.tau <= 1, "in (0, 1]"),
            "actor_average": (0 <= self.actor_average < 1, "in [0, 1)"),
            "alpha_init": (self.alpha_init > 0, "> 0"),
            "lr_actor": (self.lr_actor > 0, "> 0"),
            "lr_critic": (self.lr_critic > 0, "> 0"),
            "lr_alpha": (self.lr_alpha >= 0, ">= 0"),
            "lr_final_fraction": (0 < self.lr_final_fraction <= 1, "in (0, 1]"),
            "gamma": (0 <= self.gamma < 1, "in [0, 1)"),
            "reward_scale": (self.reward_scale > 0, "> 0"),
            "collision_value": (True, "finite"),
            "collision_forfeit": (self.collision_forfeit >= 0, ">= 0"),
            "grad_clip": (self.grad_clip >= 0, ">= 0"),
            "explore_noise": (self.explore_noise >= 0, ">= 0"),
            "explore_noise_final": (self.explore_noise_final >= 0, ">= 0"),
            "target_noise": (self.target_noise >= 0, ">= 0"),
            "target_noise_clip": (self.target_noise_clip >= 0, ">= 0"),
            "maac_policy_grad_clip": (self.maac_policy_grad_clip >= 0, ">= 0"),
            "log_std_max": (self.log_std_max > self.log_std_min, "> log_std_min"),
            "action_range": (self.action_range >= 1, ">= 1"),
        }
        for name, (ok, want) in checks.items():
            if not ok or not math.isfinite(float(getattr(self, name))):
                raise ValueError(f"TrainConfig.{name} must be {want}, got {getattr(self, name)!r}")
        if self.lr_final_fraction < 1 and self.lr_decay_from_env_steps >= self.total_env_steps:
            raise ValueError(
                "TrainConfig.lr_decay_from_env_steps must be below total_env_steps "
                f"({self.total_env_steps}) when the rates fall, got {self.lr_decay_from_env_steps}"
            )


def config_to_dict(config: TrainConfig) -> dict[str, Any]:
    """JSON-able dict of a config (the env params nested under ``env``)."""
    d = {f.name: getattr(config, f.name) for f in dataclasses.fields(config) if f.name != "env"}
    d["env"] = {f.name: getattr(config.env, f.name) for f in dataclasses.fields(config.env)}
    return json.loads(json.dumps(d, default=float, allow_nan=True))


def canonical_config_dict(d: dict[str, Any]) -> dict[str, Any]:
    """A stored config dict with every field added since it was written at its default: a new
    field's default is the behaviour the older code had, so an older run compares equal to the
    same run described by today's fields (what a ``--resume`` check needs)."""
    return config_to_dict(config_from_dict(d))


def config_from_dict(d: dict[str, Any]) -> TrainConfig:
    """Inverse of ``config_to_dict``."""
    d = dict(d)
    env = EnvParams(**d.pop("env"))
    for name in ("actor_hidden", "critic_hidden", "eval_cases"):
        if name in d:
            d[name] = tuple(d[name])
    return TrainConfig(env=env, **d)


PRESETS: dict[str, TrainConfig] = {
    # The default: one shared policy for any team size, trained on mixed teams at mixed densities
    # on a 2-core laptop CPU (see docs/training.md for the measurements behind each choice).
    "cpu": TrainConfig(
        env=EnvParams(
            num_robots=12,
            min_team_size=2,
            density_min=0.75,
            density_max=1.75,
            episode_length=80,
            progress_scale=5.0,
            margin_penalty=-0.5,
            margin_slope=2.5,
            margin_progress=1.0,
            collision_penalty=-5.0,
            goal_first=False,
            observe_neighbor_gap=True,
        ),
        num_envs=16,
        total_env_steps=300_000,
        warmup_env_steps=10_000,
        steps_per_iter=1,
        updates_per_iter=4,
        iters_per_chunk=250,
        buffer_size=200_000,
        batch_size=64,
        actor_hidden=(128, 128),
        critic_hidden=(256, 256),
        critic="knn",
        share_actor_params=True,
        action_range=1.25,
        alpha_init=0.01,
        lr_actor=3e-4,
        lr_critic=1e-3,
        gamma=0.99,
        collision_terminal=True,
        collision_forfeit=2.0,
        actor_average=0.001,
        eval_cases=("random3", "random6", "random12"),
        eval_every_chunks=8,
    ),
    # Table II of the paper, exactly; the paper's reward and its Eq. (11) observation (index
    # code, absolute position, the two other robots at any distance), one actor per robot.
    "paper": TrainConfig(
        env=EnvParams(
            obs_mode="paper",
            index_slots=3,
            num_neighbors=2,
            sensing_radius=math.inf,
            observe_neighbor_velocity=False,
        ),
        num_envs=1,
        total_env_steps=50_000 * 50,
        warmup_env_steps=1_000 * 50,
        steps_per_iter=50,
        updates_per_iter=50,
        iters_per_chunk=20,
        buffer_size=1_000_000,
        batch_size=2048,
        actor_hidden=(500, 128),
        critic_hidden=(1024, 512, 300),
        critic="per_robot",
        share_actor_params=False,
        alpha_init=0.01,
        lr_actor=1e-3,
        lr_critic=1e-3,
        tau=0.005,
        actor_delay=1,
        eval_cases=("random3",),
        eval_every_chunks=50,
    ),
}
