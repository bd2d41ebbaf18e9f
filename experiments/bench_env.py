"""Env-steps/s of the multi-robot world against JaxMARL's MPE simple_spread and NumPy baselines.

One env-step is one world advancing one step, so ``B`` parallel worlds scanned for ``S`` steps are
``B * S`` env-steps. Every figure uses 3-robot worlds (``EnvParams()``: the 2 m arena, 50-step
episodes, the relative observation with k = 4 neighbours), uniform random actions drawn before the
timed program (so that drawing them is not timed, for any contestant) and auto-reset:

* ``vmap(env.step)``: the gymnax convention, per-world auto-reset, one key per world and step;
* ``env.step_batch``: the transition is vmapped and one batched reset runs only on steps where
  some world finished;
* JaxMARL's ``MPE_simple_spread_v3`` (3 agents, 3 landmarks, continuous actions), ``vmap`` of its
  own auto-resetting ``step``, one key per world and step: the same harness, in the same process;
* a NumPy loop (one Python step per world and step) and a vectorized NumPy world (all worlds as
  arrays), both the same world as ``envs`` in float64 (``NumpyWorlds``; the test suite checks it
  step by step against ``envs``).

All worlds start together, so with the time limit they also finish together (once every 50
steps), as in the trainer. ``--staggered`` adds rows where world ``b`` starts at time
``b % episode_length``, so that some world finishes on every step: the worst case of a per-world
auto-reset (JaxMARL resets every step either way).

Compile time is excluded (ahead-of-time ``lower().compile()``). The contestants are timed in turn,
repetition by repetition, each repetition lasting at least ``--min-time`` seconds, and the best
repetition is kept, so a load that changes over time hits them alike.

    python -m experiments.bench_env             # 1, 64, 1024, 4096 worlds
    python -m experiments.bench_env --quick     # 1 and 1024 worlds, fewer repetitions
    python -m experiments.bench_env --selection 3 4 5 6   # the k-nearest selections, by team

``--selection`` times ``step_batch`` with each of the world's two k-nearest selections forced
(``lax.top_k`` and a gather, or the compare-exchange network of ``envs.world``), side by side, for
full teams of the given sizes in the 2 m arena: the measurement behind
``envs.world.EXCHANGE_MAX_OTHERS``.

JaxMARL is the benchmark-only extra ``pip install -e '.[bench]'``; without it its column is empty.
"""

from __future__ import annotations

import argparse
import json
import math
import os
import platform
import time
from collections.abc import Callable

import jax
import jax.numpy as jnp
import numpy as np

from envs import EnvParams, MultiRobotEnv, obs_dim

__all__ = ["NumpyWorlds", "bench_jax", "bench_jaxmarl", "bench_numpy", "main"]


# ---------------------------------------------------------------------------- NumPy baseline
class NumpyWorlds:
    """``num_envs`` worlds of ``envs.MultiRobotEnv`` as float64 NumPy arrays, with time-limit
    auto-reset; every team fills its slots (no team-size or density range).

    Attributes ``pos``, ``vel``, ``goal`` (``[B, N, 2]``) and ``t`` (``[B]``) may be set directly,
    e.g. to compare a transition with the JAX world. Scenes are placed as ``scenarios.random``
    places them (parallel rejection against lower-index points), redrawing until separated.
    """

    def __init__(self, params: EnvParams, num_envs: int = 1, seed: int = 0):
        if params.min_team_size not in (0, params.num_robots) or params.density_max > 0:
            raise ValueError("NumpyWorlds: full teams in a fixed arena only")
        self.p = params
        self.b, self.n, self.k = num_envs, params.num_robots, params.num_neighbors
        self.h = float(params.arena_half_size)
        self.rng = np.random.default_rng(seed)
        self.pos = np.zeros((self.b, self.n, 2))
        self.goal = np.zeros((self.b, self.n, 2))
        self.vel = np.zeros((self.b, self.n, 2))
        self.t = np.zeros(self.b, np.int64)
        self.reset(np.ones(self.b, bool))

    def _place(self, num: int) -> np.ndarray:
        h, sep = self.h, float(self.p.safe_distance)
        lower = np.tril(np.ones((self.n, self.n), bool), -1)
        pts = self.rng.uniform(-h, h, (num, self.n, 2))
        while True:
            d2 = ((pts[:, :, None] - pts[:, None]) ** 2).sum(-1)
            bad = ((d2 < sep * sep) & lower).any(-1)
            if not bad.any():
                return pts
            pts = np.where(bad[..., None], self.rng.uniform(-h, h, pts.shape), pts)

    def reset(self, where: np.ndarray) -> None:
        """Fresh scenes at rest in the worlds where ``where [B]`` holds."""
        m = int(where.sum())
        if m:
            self.pos[where] = self._place(m)
            self.goal[where] = self._place(m)
            self.vel[where] = 0.0
            self.t[where] = 0

    def _dist(self) -> np.ndarray:
        d = np.sqrt(((self.pos[:, :, None] - self.pos[:, None]) ** 2).sum(-1))
        d[:, np.arange(self.n), np.arange(self.n)] = np.inf
        return d

    def obs(self) -> np.ndarray:
        """``[B, N, obs_dim]`` in ``envs.obs_layout(params)``'s columns."""
        p, n, k = self.p, self.n, self.k
        cols = []
        if p.index_slots:
            code = np.eye(p.index_slots)[np.arange(n) % p.index_slots]
            cols.append(np.broadcast_to(code, (self.b, n, p.index_slots)))
        goal_rel = self.goal - self.pos
        cols.append(self.vel)
        if p.obs_mode == "paper":
            cols += [self.pos, goal_rel]
        else:
            g = np.sqrt((goal_rel**2).sum(-1, keepdims=True))
            cols.append(goal_rel * np.minimum(1.0, p.goal_obs_clip / np.maximum(g, 1e-9)))
            walls = np.concatenate([self.h - self.pos, self.h + self.pos], axis=-1)
            cols.append(np.minimum(walls[..., [0, 2, 1, 3]], p.sensing_radius))
        if k:
            width = 5 if p.observe_neighbor_velocity else 3
            slots = np.zeros((self.b, n, k, width))
            kk = min(k, n - 1)
            if kk > 0:
                d = self._dist()
                nbr = np.argsort(d, axis=-1, kind="stable")[..., :kk]  # [B, N, kk]
                vis = np.take_along_axis(d, nbr, axis=-1) <= p.sensing_radius
                take = lambda a: np.take_along_axis(a[:, None], nbr[..., None], axis=2)
                slots[..., :kk, 0:2] = take(self.pos) - self.pos[:, :, None]
                if p.observe_neighbor_velocity:
                    slots[..., :kk, 2:4] = take(self.vel) - self.vel[:, :, None]
                slots[..., :kk, -1] = 1.0
                slots[..., :kk, :] *= vis[..., None]
            cols.append(slots.reshape(self.b, n, -1))
        cols.append(np.full((self.b, n, 1), p.safe_distance))
        return np.concatenate(cols, axis=-1)

    def step_env(self, action: np.ndarray):
        """The bare transition of every world: ``obs, reward, terminated, truncated, info``."""
        p = self.p
        action = np.asarray(action, np.float64)
        invalid = ~np.isfinite(action).all(axis=-1)
        a = np.clip(np.where(invalid[..., None], 0.0, action), -1.0, 1.0) * p.max_accel
        vel = (1.0 - p.damping) * self.vel + a * p.dt
        speed = np.sqrt((vel**2).sum(-1, keepdims=True))
        vel = vel * np.minimum(1.0, p.max_speed / np.maximum(speed, 1e-12))
        pos = self.pos + vel * p.dt
        wall = np.abs(pos) > self.h
        pos = np.clip(pos, -self.h, self.h)
        vel[wall] = 0.0
        d_old = np.sqrt(((self.pos - self.goal) ** 2).sum(-1))
        self.pos, self.vel, self.t = pos, vel, self.t + 1
        d_goal = np.sqrt(((pos - self.goal) ** 2).sum(-1))
        margin = self._dist().min(axis=-1) - p.safe_distance
        reached = d_goal < p.goal_radius
        collide = margin < 0
        near = (margin >= 0) & (margin < p.r_th)
        progress = p.progress_scale * (d_old - d_goal)
        shaped = np.where(
            near,
            p.margin_penalty
            + p.margin_slope * np.where(near, margin, 0.0)
            + p.margin_progress * progress,
            progress,
        )
        if p.goal_first:
            reward = np.where(
                reached, p.goal_reward, np.where(collide, p.collision_penalty, shaped)
            )
        else:
            reward = np.where(
                collide, p.collision_penalty, np.where(reached, p.goal_reward, shaped)
            )
        terminated = reached.all(-1) if p.terminate_on_success else np.zeros(self.b, bool)
        truncated = (self.t >= p.episode_length) & ~terminated
        info = {"reached": reached, "collisions": collide, "invalid_action": invalid}
        return self.obs(), reward, terminated, truncated, info

    def step(self, action: np.ndarray):
        """``step_env`` then a fresh scene in every world whose episode ended (auto-reset)."""
        obs, reward, terminated, truncated, info = self.step_env(action)
        done = terminated | truncated
        if done.any():
            info["final_obs"] = obs
            self.reset(done)
            obs = self.obs()
        return obs, reward, terminated, truncated, info


def _timed(run: Callable[[], object], units: int, min_time: float) -> Callable[[], float]:
    """A repetition of ``run`` (``units`` env-steps per call) lasting at least ``min_time``
    seconds: returns env-steps/s."""
    t0 = time.perf_counter()
    run()
    calls = max(1, math.ceil(min_time / max(time.perf_counter() - t0, 1e-9)))

    def rep() -> float:
        t0 = time.perf_counter()
        for _ in range(calls):
            run()
        return calls * units / (time.perf_counter() - t0)

    return rep


def bench_numpy(
    params: EnvParams, num_envs: int, steps: int, vectorized: bool, min_time: float, seed: int = 0
) -> Callable[[], float]:
    """A repetition timer (``_timed``) of ``num_envs`` NumPy worlds stepped ``steps`` times with
    random actions: one ``NumpyWorlds`` of them all (``vectorized``) or a Python loop over
    ``num_envs`` one-world ones."""
    rng = np.random.default_rng(seed + 1)
    n = params.num_robots
    actions = rng.uniform(-1.0, 1.0, (steps, num_envs, n, 2))
    if vectorized:
        worlds = NumpyWorlds(params, num_envs, seed)

        def run() -> None:
            for a in actions:
                worlds.step(a)
    else:
        singles = [NumpyWorlds(params, 1, seed + i) for i in range(num_envs)]

        def run() -> None:
            for a in actions:
                for w, ai in zip(singles, a, strict=True):
                    w.step(ai[None])

    return _timed(run, num_envs * steps, min_time)


# ---------------------------------------------------------------------------- JAX
def _scan_timer(
    step, state, actions, num_envs: int, min_time: float
) -> tuple[Callable[[], float], float]:
    """Compiles ``lax.scan`` of ``step(key, state, action) -> (obs_sum, state)`` over the
    pre-drawn ``actions [S, ...]`` of ``num_envs`` worlds (the state carried from call to call, so
    episodes keep ending and resetting); returns a repetition timer and the compile seconds."""
    steps = actions.shape[0]

    def program(key, state, actions):
        def body(carry, action):
            key, state, acc = carry
            key, k_step = jax.random.split(key)
            total, state = step(k_step, state, action)
            # Consume obs and reward so that neither is dead code, as in a training loop.
            return (key, state, acc + total), None

        (key, state, acc), _ = jax.lax.scan(body, (key, state, jnp.float32(0.0)), actions)
        return key, state, acc

    key = jax.random.key(0)
    t0 = time.perf_counter()
    compiled = jax.jit(program).lower(key, state, actions).compile()
    compile_s = time.perf_counter() - t0
    carry = [key, state]

    def run() -> None:
        carry[0], carry[1], acc = compiled(carry[0], carry[1], actions)
        jax.block_until_ready(acc)
        if not bool(jnp.isfinite(acc)):
            raise RuntimeError("non-finite rollout")

    return _timed(run, num_envs * steps, min_time), compile_s


def bench_jax(
    params: EnvParams,
    num_envs: int,
    steps: int,
    mode: str,
    min_time: float,
    staggered: bool = False,
) -> tuple[Callable[[], float], float]:
    """``(repetition timer, compile seconds)`` of ``num_envs`` worlds of ``envs`` scanned
    ``steps`` steps; ``mode`` is ``"vmap_step"`` (``vmap(env.step)``) or ``"step_batch"``."""
    env = MultiRobotEnv()
    n = params.num_robots
    _, state = jax.jit(env.reset_batch, static_argnums=(1, 2))(jax.random.key(1), params, num_envs)
    if staggered:
        state = state.replace(time=jnp.arange(num_envs, dtype=jnp.int32) % params.episode_length)
    actions = jax.random.uniform(jax.random.key(2), (steps, num_envs, n, 2), minval=-1, maxval=1)
    vstep = jax.vmap(env.step, (0, 0, 0, None))

    def step(key, state, action):
        if mode == "vmap_step":
            obs, state, reward, *_ = vstep(jax.random.split(key, num_envs), state, action, params)
        elif mode == "step_batch":
            obs, state, reward, *_ = env.step_batch(key, state, action, params)
        else:
            raise ValueError(f"mode must be 'vmap_step' or 'step_batch', got {mode!r}")
        return obs.sum() + reward.sum(), state

    return _scan_timer(step, state, actions, num_envs, min_time)


def bench_jaxmarl(
    num_envs: int, steps: int, min_time: float
) -> tuple[Callable[[], float], float] | None:
    """``(repetition timer, compile seconds)`` of JaxMARL's ``MPE_simple_spread_v3`` (3 agents,
    continuous actions uniform in [0, 1]^5), ``vmap`` of its auto-resetting ``step`` with one key
    per world and step, in the same harness as ``bench_jax``; ``None`` without ``jaxmarl``."""
    try:
        import jaxmarl
    except ImportError:
        return None
    env = jaxmarl.make("MPE_simple_spread_v3", action_type="Continuous")
    agents = env.agents
    _, state = jax.jit(jax.vmap(env.reset))(jax.random.split(jax.random.key(1), num_envs))
    actions = jax.random.uniform(jax.random.key(2), (steps, len(agents), num_envs, 5))
    vstep = jax.vmap(env.step)

    def step(key, state, action):
        acts = {a: action[i] for i, a in enumerate(agents)}
        obs, state, reward, _, _ = vstep(jax.random.split(key, num_envs), state, acts)
        total = sum(o.sum() for o in obs.values()) + sum(r.sum() for r in reward.values())
        return total, state

    return _scan_timer(step, state, actions, num_envs, min_time)


# ---------------------------------------------------------------------------- report
def _fmt(rate: float | None) -> str:
    if rate is None:
        return "-"
    return f"{rate / 1e6:.3f} M" if rate >= 1e5 else f"{rate / 1e3:.1f} k"


def _ratio(a: float | None, b: float | None) -> str:
    return "-" if a is None or b is None else f"{a / b:.1f}x"


def machine() -> str:
    try:
        usable = len(os.sched_getaffinity(0))
    except AttributeError:  # not on Linux
        usable = os.cpu_count()
    dev = jax.devices()[0]
    try:
        load = " load {:.1f} {:.1f} {:.1f},".format(*os.getloadavg())
    except OSError:
        load = ""
    return (
        f"{platform.machine()} {platform.processor() or platform.system()}, "
        f"{os.cpu_count()} CPUs ({usable} usable),{load} jax {jax.__version__}, "
        f"backend {jax.default_backend()} ({dev.device_kind}), numpy {np.__version__}, "
        f"python {platform.python_version()}"
    )


def _jaxmarl_version() -> str | None:
    try:
        from importlib.metadata import version

        return version("jaxmarl")
    except Exception:  # not installed
        return None


def _best_of(timers: dict[str, Callable[[], float]], reps: int) -> dict[str, float]:
    """The best env-steps/s of each contestant over ``reps`` repetitions, timed in turn,
    repetition by repetition (so a load that changes over time hits them alike)."""
    best = dict.fromkeys(timers, 0.0)
    for _ in range(reps):
        for name, rep in timers.items():
            best[name] = max(best[name], rep())
    return best


def measure(
    sizes: list[int],
    steps: int,
    reps: int,
    min_time: float,
    staggered: bool,
    numpy_loop_max: int,
) -> list[dict]:
    """One row per world count: best env-steps/s of every contestant (``None``: not run)."""
    params = EnvParams()
    rows = []
    for b in sizes:
        timers: dict[str, Callable[[], float]] = {}
        compile_s: dict[str, float] = {}
        for mode in ("vmap_step", "step_batch"):
            timers[mode], compile_s[mode] = bench_jax(params, b, steps, mode, min_time)
            if staggered:
                name = f"{mode}_staggered"
                timers[name], compile_s[name] = bench_jax(params, b, steps, mode, min_time, True)
        jm = bench_jaxmarl(b, steps, min_time)
        if jm is not None:
            timers["jaxmarl"], compile_s["jaxmarl"] = jm
        np_steps = max(2, min(steps, 20000 // b))
        timers["numpy_vectorized"] = bench_numpy(params, b, np_steps, True, min_time)
        if b <= numpy_loop_max:
            timers["numpy_loop"] = bench_numpy(params, b, max(2, np_steps // 10), False, min_time)
        best = _best_of(timers, reps)
        row = {"worlds": b, "compile_s": compile_s}
        for name in (
            "vmap_step",
            "step_batch",
            "vmap_step_staggered",
            "step_batch_staggered",
            "jaxmarl",
            "numpy_loop",
            "numpy_vectorized",
        ):
            row[name] = best.get(name)
        rows.append(row)
        print(f"  {b} worlds done", flush=True)
    return rows


def bench_selection(
    teams: list[int], sizes: list[int], steps: int, reps: int, min_time: float
) -> list[dict]:
    """``step_batch`` env-steps/s with the top_k and the compare-exchange selection forced, per
    team size and world count (the switch is read when the program is traced)."""
    from envs import world

    saved, rows = world.EXCHANGE_MAX_OTHERS, []
    try:
        for n in teams:
            params = EnvParams(num_robots=n)
            for b in sizes:
                timers = {}
                for name, others in (("top_k", 0), ("exchange", n - 1)):
                    world.EXCHANGE_MAX_OTHERS = others
                    timers[name] = bench_jax(params, b, steps, "step_batch", min_time)[0]
                rows.append({"robots": n, "worlds": b, **_best_of(timers, reps)})
    finally:
        world.EXCHANGE_MAX_OTHERS = saved
    print("\n| robots | worlds | `step_batch`, top_k | `step_batch`, compare-exchange | ratio |")
    print("|---:|---:|---:|---:|---:|")
    for r in rows:
        print(
            f"| {r['robots']} | {r['worlds']} | {_fmt(r['top_k'])} | {_fmt(r['exchange'])} "
            f"| {r['exchange'] / r['top_k']:.2f}x |"
        )
    return rows


def report(rows: list[dict], staggered: bool) -> None:
    print(
        "\n| worlds | `vmap(env.step)` | `env.step_batch` | JaxMARL simple_spread "
        "| vmap / JaxMARL | step_batch / JaxMARL | NumPy loop | NumPy vectorized "
        "| vmap / NumPy vec. | step_batch / NumPy vec. |"
    )
    print("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|")
    for r in rows:
        vm, sb, jm, vec = r["vmap_step"], r["step_batch"], r["jaxmarl"], r["numpy_vectorized"]
        print(
            f"| {r['worlds']} | {_fmt(vm)} | {_fmt(sb)} | {_fmt(jm)} | {_ratio(vm, jm)} "
            f"| {_ratio(sb, jm)} | {_fmt(r['numpy_loop'])} | {_fmt(vec)} | {_ratio(vm, vec)} "
            f"| {_ratio(sb, vec)} |"
        )
    if staggered:
        print(
            "\nStaggered episodes (world b starts at time b % episode_length: some world "
            "finishes on every step):\n"
        )
        print(
            "| worlds | `vmap(env.step)` | `env.step_batch` "
            "| vmap / JaxMARL | step_batch / JaxMARL |"
        )
        print("|---:|---:|---:|---:|---:|")
        for r in rows:
            vm, sb, jm = r["vmap_step_staggered"], r["step_batch_staggered"], r["jaxmarl"]
            print(
                f"| {r['worlds']} | {_fmt(vm)} | {_fmt(sb)} | {_ratio(vm, jm)} | {_ratio(sb, jm)} |"
            )
    print("\ncompile seconds:", {r["worlds"]: r["compile_s"] for r in rows})


def main(argv: list[str] | None = None) -> dict:
    ap = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    ap.add_argument("--quick", action="store_true", help="1 and 1024 worlds, 2 repetitions")
    ap.add_argument(
        "--sizes",
        type=int,
        nargs="+",
        default=None,
        help="parallel worlds (default 1 64 1024 4096; with --quick 1 1024)",
    )
    ap.add_argument("--steps", type=int, default=100, help="lax.scan length")
    ap.add_argument("--reps", type=int, default=None, help="repetitions (best is kept)")
    ap.add_argument("--min-time", type=float, default=0.2, help="seconds per repetition")
    ap.add_argument("--staggered", action="store_true", help="also staggered episode starts")
    ap.add_argument(
        "--numpy-loop-max", type=int, default=4096, help="largest world count of the NumPy loop"
    )
    ap.add_argument(
        "--selection",
        type=int,
        nargs="+",
        default=None,
        metavar="ROBOTS",
        help="instead: step_batch with each k-nearest selection forced, for these team sizes",
    )
    ap.add_argument("--json", default=None, help="also write the results to this JSON file")
    args = ap.parse_args(argv)
    reps = args.reps or (2 if args.quick else 5)
    sizes = args.sizes or ([1, 1024] if args.quick else [1, 64, 1024, 4096])
    if args.selection:
        print(f"machine: {machine()}; scan {args.steps} steps, best of {reps}")
        rows = bench_selection(args.selection, sizes, args.steps, reps, args.min_time)
        return {"machine": machine(), "selection": rows, "steps": args.steps}

    params = EnvParams()
    print(f"machine: {machine()}")
    print(f"jaxmarl: {_jaxmarl_version() or 'not installed'}")
    print(
        f"world: {params.num_robots} robots, k={params.num_neighbors}, "
        f"obs_dim={obs_dim(params)}, "
        f"episode_length={params.episode_length}; scan {args.steps} steps, best of {reps}"
    )
    rows = measure(sizes, args.steps, reps, args.min_time, args.staggered, args.numpy_loop_max)
    report(rows, args.staggered)
    result = {
        "machine": machine(),
        "jaxmarl": _jaxmarl_version(),
        "rows": rows,
        "steps": args.steps,
    }
    if args.json:
        with open(args.json, "w") as f:
            json.dump(result, f, indent=2)
    return result


if __name__ == "__main__":
    main()
