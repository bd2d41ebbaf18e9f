"""Env-steps/s of the multi-robot world: JAX (jit + vmap + ``lax.scan``) against a NumPy loop.

One env-step is one world advancing one step, so ``B`` parallel worlds scanned for ``S`` steps are
``B * S`` env-steps. Every figure uses 3-robot worlds (``EnvParams()``), uniform random actions in
[-1, 1]^2 and auto-reset, and measures two ways of batching the JAX world:

* ``vmap(env.step)``: gymnax's per-world auto-reset; every world draws a fresh scene every step and
  keeps it only where its episode ended;
* ``env.step_batch``: the transition is vmapped and one batched reset runs under ``lax.cond`` only
  on steps where some world finished.

Compile time is measured separately (ahead-of-time ``lower().compile()``) and excluded from the
rates; each rate is the best of a few repetitions, each ending with ``block_until_ready``. The
NumPy baseline is the same world (double integrator, per-axis action clipping, speed cap, wall
clipping, Eq. (13) reward, Eq. (11) observation with k nearest neighbours, time-limit auto-reset
with rejection-sampled scenes) written as a plain Python/NumPy loop over one world.

    python -m experiments.bench_env            # 1, 64, 1024, 4096 worlds (about 1-2 minutes)
    python -m experiments.bench_env --quick    # 1 and 1024 worlds, fewer repetitions
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time

import jax
import jax.numpy as jnp
import numpy as np

from envs import EnvParams, MultiRobotEnv

__all__ = ["NumpyWorld", "bench_jax", "bench_numpy", "main"]


# ---------------------------------------------------------------------------- NumPy baseline
class NumpyWorld:
    """One world of ``envs.MultiRobotEnv`` in plain NumPy (float64), with time-limit auto-reset.

    Attributes ``pos``, ``vel``, ``goal`` (``[N, 2]``) and ``t`` may be set directly, e.g. to
    compare one transition with the JAX world.
    """

    def __init__(self, params: EnvParams, seed: int = 0):
        self.p = params
        self.rng = np.random.default_rng(seed)
        self.n = params.num_robots
        self.k = params.num_neighbors
        self.tries = 4 + 2 * self.n
        self.reset()

    def _place(self) -> np.ndarray:
        h, sep = self.p.arena_half_size, self.p.safe_distance
        pts = np.empty((self.n, 2))
        cand = self.rng.uniform(-h, h, (self.n, self.tries, 2))
        pts[0] = cand[0, 0]
        for i in range(1, self.n):
            dmin = np.sqrt(((cand[i][:, None, :] - pts[None, :i]) ** 2).sum(-1)).min(axis=1)
            ok = dmin >= sep
            pts[i] = cand[i, np.argmax(ok) if ok.any() else np.argmax(dmin)]
        return pts

    def reset(self) -> np.ndarray:
        self.pos = self._place()
        self.goal = self._place()
        self.vel = np.zeros((self.n, 2))
        self.t = 0
        return self.obs()

    def _dist(self) -> np.ndarray:
        diff = self.pos[:, None, :] - self.pos[None, :, :]
        d = np.sqrt((diff**2).sum(-1))
        np.fill_diagonal(d, np.inf)
        return d

    def obs(self) -> np.ndarray:
        p, n, k = self.p, self.n, self.k
        cols = []
        if p.index_slots:
            cols.append(np.eye(p.index_slots)[np.arange(n) % p.index_slots])
        cols += [self.vel, self.pos, self.goal - self.pos]
        if k:
            width = 5 if p.observe_neighbor_velocity else 3
            slots = np.zeros((n, k, width))
            kk = min(k, n - 1)
            if kk:
                d = self._dist()
                nbr = np.argsort(d, axis=1, kind="stable")[:, :kk]
                dn = np.take_along_axis(d, nbr, axis=1)
                vis = dn <= p.sensing_radius
                slots[:, :kk, 0:2] = self.pos[nbr] - self.pos[:, None, :]
                if p.observe_neighbor_velocity:
                    slots[:, :kk, 2:4] = self.vel[nbr] - self.vel[:, None, :]
                slots[:, :kk, -1] = 1.0
                slots[:, :kk] *= vis[..., None]
            cols.append(slots.reshape(n, -1))
        cols.append(np.full((n, 1), p.safe_distance))
        return np.concatenate(cols, axis=1)

    def step_env(self, action: np.ndarray):
        """The bare transition: ``obs, reward, terminated, truncated, info`` (no reset)."""
        p = self.p
        action = np.asarray(action, np.float64)
        invalid = ~np.isfinite(action).all(axis=1)
        a = np.clip(np.where(invalid[:, None], 0.0, action), -1.0, 1.0) * p.max_accel
        vel = (1.0 - p.damping) * self.vel + a * p.dt
        speed = np.sqrt((vel**2).sum(-1, keepdims=True))
        vel = np.where(speed > p.max_speed, vel * (p.max_speed / np.maximum(speed, 1e-300)), vel)
        pos = self.pos + vel * p.dt
        h = p.arena_half_size
        wall = np.abs(pos) > h
        pos = np.clip(pos, -h, h)
        vel[wall] = 0.0
        d_old = np.sqrt(((self.pos - self.goal) ** 2).sum(-1))
        self.pos, self.vel, self.t = pos, vel, self.t + 1
        d_goal = np.sqrt(((pos - self.goal) ** 2).sum(-1))
        margin = self._dist().min(axis=1) - p.safe_distance
        reached = d_goal < p.goal_radius
        reward = np.where(
            reached,
            p.goal_reward,
            np.where(
                margin < 0,
                p.collision_penalty,
                np.where(
                    margin < p.r_th,
                    p.margin_penalty + p.margin_slope * np.where(margin < p.r_th, margin, 0.0),
                    p.progress_scale * (d_old - d_goal),
                ),
            ),
        )
        terminated = bool(p.terminate_on_success and reached.all())
        truncated = (self.t >= p.episode_length) and not terminated
        info = {"reached": reached, "collisions": margin < 0, "invalid_action": invalid}
        return self.obs(), reward, terminated, truncated, info

    def step(self, action: np.ndarray):
        """``step_env`` then, when the episode ended, a fresh scene (auto-reset)."""
        obs, reward, terminated, truncated, info = self.step_env(action)
        if terminated or truncated:
            info["final_obs"] = obs
            obs = self.reset()
        return obs, reward, terminated, truncated, info


def bench_numpy(params: EnvParams, steps: int, reps: int, seed: int = 0) -> float:
    """Best-of-``reps`` env-steps/s of ``NumpyWorld`` over ``steps`` random-action steps."""
    world = NumpyWorld(params, seed)
    rng = np.random.default_rng(seed + 1)
    n = params.num_robots
    best = 0.0
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(steps):
            world.step(rng.uniform(-1.0, 1.0, (n, 2)))
        best = max(best, steps / (time.perf_counter() - t0))
    return best


# ---------------------------------------------------------------------------- JAX
def _rollout_fn(env: MultiRobotEnv, params: EnvParams, num_envs: int, steps: int, mode: str):
    n = params.num_robots
    batched_step = jax.vmap(env.step, (0, 0, 0, None))

    def run(key, state):
        def body(carry, _):
            key, state, acc = carry
            key, k_act, k_step = jax.random.split(key, 3)
            action = jax.random.uniform(k_act, (num_envs, n, 2), minval=-1.0, maxval=1.0)
            if mode == "vmap_step":
                keys = jax.random.split(k_step, num_envs)
                obs, state, reward, *_ = batched_step(keys, state, action, params)
            else:
                obs, state, reward, *_ = env.step_batch(k_step, state, action, params)
            # Consume obs and reward so that neither is dead code, as in a training loop.
            return (key, state, acc + obs.sum() + reward.sum()), None

        (key, state, acc), _ = jax.lax.scan(body, (key, state, jnp.float32(0.0)), None, steps)
        return key, state, acc

    return jax.jit(run)


def bench_jax(
    params: EnvParams, num_envs: int, steps: int, reps: int, mode: str, min_time: float = 0.05
) -> tuple[float, float]:
    """``(best env-steps/s, compile seconds)`` for ``num_envs`` worlds scanned ``steps`` steps.

    ``mode`` is ``"vmap_step"`` (``vmap(env.step)``) or ``"step_batch"`` (``env.step_batch``).
    Each repetition runs enough consecutive scans to last at least ``min_time`` seconds, carrying
    the state over, so that episodes keep ending and resetting as in training.
    """
    env = MultiRobotEnv()
    key = jax.random.key(0)
    _, state = jax.jit(env.reset_batch, static_argnums=(1, 2))(key, params, num_envs)
    fn = _rollout_fn(env, params, num_envs, steps, mode)
    t0 = time.perf_counter()
    compiled = fn.lower(key, state).compile()
    compile_s = time.perf_counter() - t0

    key, state, acc = compiled(key, state)  # warm-up run
    jax.block_until_ready(acc)
    t0 = time.perf_counter()
    key, state, acc = compiled(key, state)
    jax.block_until_ready(acc)
    calls = max(1, math.ceil(min_time / max(time.perf_counter() - t0, 1e-9)))
    best = 0.0
    for _ in range(reps):
        t0 = time.perf_counter()
        for _ in range(calls):
            key, state, acc = compiled(key, state)
        jax.block_until_ready((state, acc))
        best = max(best, calls * num_envs * steps / (time.perf_counter() - t0))
    if not bool(jnp.isfinite(acc)):
        raise RuntimeError(f"non-finite rollout in {mode} with {num_envs} worlds")
    return best, compile_s


# ---------------------------------------------------------------------------- report
def _fmt(rate: float) -> str:
    return f"{rate / 1e6:.3f} M" if rate >= 1e5 else f"{rate / 1e3:.1f} k"


def machine() -> str:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count()
    dev = jax.devices()[0]
    return (
        f"{platform.machine()} {platform.processor() or platform.system()}, "
        f"{os.cpu_count()} CPUs ({usable} usable), jax {jax.__version__}, "
        f"backend {jax.default_backend()} ({dev.device_kind}), numpy {np.__version__}, "
        f"python {platform.python_version()}"
    )


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="fewer repetitions and NumPy steps")
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=None,
        help="parallel worlds (default 1 64 1024 4096; with --quick 1 1024)",
    )
    ap.add_argument("--steps", type=int, default=100, help="lax.scan length")
    ap.add_argument("--reps", type=int, default=None, help="repetitions (best is kept)")
    ap.add_argument("--numpy-steps", type=int, default=None, help="steps of the NumPy loop")
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    reps = args.reps or (2 if args.quick else 5)
    np_steps = args.numpy_steps or (3000 if args.quick else 20000)
    sizes = args.sizes or ([1, 1024] if args.quick else [1, 64, 1024, 4096])

    params = EnvParams()
    print(f"machine: {machine()}")
    print(
        f"world: {params.num_robots} robots, k={params.num_neighbors}, "
        f"episode_length={params.episode_length}, scan {args.steps} steps, best of {reps}\n"
    )
    np_rate = bench_numpy(params, np_steps, reps)
    rows = []
    for b in sizes:
        vm, vm_c = bench_jax(params, b, args.steps, reps, "vmap_step")
        sb, sb_c = bench_jax(params, b, args.steps, reps, "step_batch")
        rows.append(
            {
                "worlds": b,
                "vmap_step": vm,
                "vmap_step_compile_s": vm_c,
                "step_batch": sb,
                "step_batch_compile_s": sb_c,
            }
        )

    print(
        "| worlds | `vmap(env.step)` env-steps/s | `env.step_batch` env-steps/s "
        "| vs NumPy (vmap / step_batch) | compile s (vmap / step_batch) |"
    )
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['worlds']} | {_fmt(r['vmap_step'])} | {_fmt(r['step_batch'])} "
            f"| {r['vmap_step'] / np_rate:.1f}x / {r['step_batch'] / np_rate:.1f}x "
            f"| {r['vmap_step_compile_s']:.2f} / {r['step_batch_compile_s']:.2f} |"
        )
    print(f"| NumPy loop, 1 world | {_fmt(np_rate)} | | 1.0x | |")
    result = {"machine": machine(), "numpy": np_rate, "rows": rows, "steps": args.steps}
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
