"""Speed of the fused MASAC training loop against the machine's FLOP limit and an unfused loop.

    python -m experiments.bench_train [--batches 256 2048] [--iters 20] [--quick]

For the paper's networks (actors [500, 128], twin critics [1024, 512, 300]) at each mini-batch size,
in one process:
  * fused: one jitted ``lax.scan`` chunk (env step + buffer write + one update per iteration);
  * FLOP limit: the update's FLOPs (XLA cost analysis of the compiled update) divided by the
    throughput of a bare jitted chain of matmuls with the critic's layer shapes at that batch
    (forward and backward), i.e. what the update would take if it ran at matmul speed;
  * unfused: a Python loop calling a jitted env step and a jitted update each iteration.
Prints updates/s, env-steps/s and the ratios.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import platform
import time

import jax
import numpy as np

from masac_jax.buffer import buffer_add, buffer_sample
from masac_jax.config import PRESETS
from masac_jax.train import make_train


def _best(fn, reps: int) -> float:
    times = []
    for _ in range(reps):
        t0 = time.perf_counter()
        jax.block_until_ready(fn())
        times.append(time.perf_counter() - t0)
    return min(times)


def matmul_throughput(batch: int, widths: list[int], reps: int = 5) -> float:
    """FLOP/s of a jitted forward+backward chain of dense layers (relu) at this batch."""
    keys = jax.random.split(jax.random.PRNGKey(0), len(widths))
    ws = [
        jax.random.normal(k, (a, b)) / np.sqrt(a)
        for k, a, b in zip(keys[1:], widths[:-1], widths[1:], strict=True)
    ]
    x = jax.random.normal(keys[0], (batch, widths[0]))

    def loss(ws, x):
        for w in ws:
            x = jax.nn.relu(x @ w)
        return x.sum()

    f = jax.jit(jax.value_and_grad(loss))
    jax.block_until_ready(f(ws, x))
    flops = sum(6 * batch * a * b for a, b in zip(widths[:-1], widths[1:], strict=True))
    return flops / _best(lambda: f(ws, x), reps)


def bench(batch: int, iters: int, reps: int) -> dict[str, float]:
    base = PRESETS["paper"]
    cfg = dataclasses.replace(
        base,
        num_envs=16,
        steps_per_iter=1,
        updates_per_iter=1,
        iters_per_chunk=iters,
        batch_size=batch,
        buffer_size=max(4096, 2 * batch),
        warmup_env_steps=max(4096, 2 * batch),
        total_env_steps=max(4096, 2 * batch) + 16 * iters,
    )
    tr = make_train(cfg)
    hp = cfg.default_hparams()
    ts = jax.jit(tr.warmup)(jax.jit(tr.init)(jax.random.PRNGKey(0), hp), hp)
    jax.block_until_ready(ts)

    chunk = jax.jit(tr.chunk)
    t0 = time.perf_counter()
    jax.block_until_ready(chunk(ts, hp))
    compile_s = time.perf_counter() - t0
    fused = _best(lambda: chunk(ts, hp), reps) / iters

    algo = tr.algorithm
    batch_data = buffer_sample(ts.buffer, jax.random.PRNGKey(1), batch)
    update = jax.jit(algo.update)
    compiled = update.lower(ts.algo, batch_data, jax.random.PRNGKey(2), hp).compile()
    cost = compiled.cost_analysis()
    cost = cost[0] if isinstance(cost, list | tuple) else cost
    flops = float(cost.get("flops", 0.0))
    n, d = ts.obs.shape[-2:]
    gdim = n * (6 if cfg.env.global_state_velocities else 4)  # Eq. (12)'s global state
    widths = [gdim + n * d + n * 2, *cfg.critic_hidden, 1]
    throughput = matmul_throughput(batch, widths)
    flop_limit = flops / throughput

    # Unfused: a Python loop of jitted pieces, with host round trips each iteration.
    from envs import MultiRobotEnv
    from masac_jax.buffer import Transition

    world = MultiRobotEnv()
    p = cfg.env
    step = jax.jit(lambda k, s, a: world.step_batch(k, s, a, p))
    explore = jax.jit(algo.explore)
    add = jax.jit(buffer_add)
    sample = jax.jit(buffer_sample, static_argnums=2)

    def unfused_iter(state, buf, obs, algo_state, key):
        k1, k2, k3, k4 = jax.random.split(key, 4)
        action = explore(algo_state, obs, k1, 0)
        obs2, state2, r, te, tr_, info = step(k2, state, action)
        fin = info["final_state"]
        t = Transition(
            obs=obs,
            action=action,
            reward=r,
            next_obs=info["final_obs"],
            terminated=te,
            pos=state.pos,
            vel=state.vel,
            next_pos=fin.pos,
            next_vel=fin.vel,
            goal=state.goal,
            active=state.active,
        )
        buf = add(buf, t)
        algo_state, m = update(algo_state, sample(buf, k3, batch), k4, hp)
        float(m["critic_loss"])  # the host reads a metric each step, as a plain loop does
        return state2, buf, obs2, algo_state

    args = (ts.env_state, ts.buffer, ts.obs, ts.algo)
    unfused_iter(*args, jax.random.PRNGKey(3))  # compile
    keys = jax.random.split(jax.random.PRNGKey(4), iters)

    def run_unfused():
        a = args
        for k in keys:
            a = unfused_iter(*a, k)
        return a[-1]

    unfused = _best(run_unfused, max(1, reps - 1)) / iters
    return {
        "batch": batch,
        "fused_s_per_update": fused,
        "unfused_s_per_update": unfused,
        "flop_limit_s_per_update": flop_limit,
        "update_gflop": flops / 1e9,
        "matmul_gflops": throughput / 1e9,
        "compile_s": compile_s,
        "env_steps_per_update": cfg.env_steps_per_iter,
    }


def main(argv: list[str] | None = None) -> list[dict[str, float]]:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--batches", type=int, nargs="+", default=[256, 2048])
    ap.add_argument("--iters", type=int, default=20, help="iterations per timed chunk")
    ap.add_argument("--reps", type=int, default=3)
    ap.add_argument("--quick", action="store_true", help="batch 256 only, 5 iterations")
    args = ap.parse_args(argv)
    if args.quick:
        args.batches, args.iters, args.reps = [256], 5, 2
    print(
        f"machine: {platform.machine()}, {os.cpu_count()} CPUs, jax {jax.__version__}, "
        f"backend {jax.default_backend()}; paper networks, 3 robots, 16 worlds"
    )
    rows = [bench(b, args.iters, args.reps) for b in args.batches]
    print(
        "\n| batch | fused updates/s | env-steps/s | FLOP-limit updates/s | fused / limit time "
        "| unfused updates/s | unfused / fused time | GFLOP/update | matmul GFLOP/s |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['batch']} | {1 / r['fused_s_per_update']:.2f} | "
            f"{r['env_steps_per_update'] / r['fused_s_per_update']:.0f} | "
            f"{1 / r['flop_limit_s_per_update']:.2f} | "
            f"{r['fused_s_per_update'] / r['flop_limit_s_per_update']:.2f}x | "
            f"{1 / r['unfused_s_per_update']:.2f} | "
            f"{r['unfused_s_per_update'] / r['fused_s_per_update']:.2f}x | "
            f"{r['update_gflop']:.2f} | {r['matmul_gflops']:.1f} |"
        )
    return rows


if __name__ == "__main__":
    main()
