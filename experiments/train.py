"""Multi-seed MASAC training: one jitted, seed-vmapped program; host loop over chunks.

    python -m experiments.train --preset cpu --seeds 4 --out runs/NAME [--FIELD VALUE ...]
    python -m experiments.train --resume --out runs/NAME     # continue a stopped run

Every ``TrainConfig`` field is a flag (``--help`` lists them with the run options; the preset sets
the defaults). Writes ``config.json``, ``metrics.csv`` (per chunk and seed), ``eval.csv`` (held-out
evaluation at each checkpoint), ``reward_curve.png``, orbax checkpoints under ``checkpoints/`` and
``eval.json``. ``--resume`` continues the run in ``--out`` with the config of its own
``config.json``; a flag that changes it is refused, naming the field, except the fields of
``masac_jax.checkpoint.RESUMABLE_FIELDS``, and a later stage that begins after the run's newest
checkpoint, which a run of the resulting config would have reached unchanged: lane scenes
(``--env.lane-fraction``, ``--lane-from-env-steps``) or a cool-down of the learning rates
(``--lr-final-fraction``, ``--lr-decay-from-env-steps``) added to a run of constant rates. With
several devices the seeds are sharded along a ``seed`` mesh axis; across processes, pass
``--coordinator HOST:PORT --num-processes P --process-id I`` and the same ``--out`` to every
process (JAX's multi-controller runtime).
"""

from __future__ import annotations

import argparse
import dataclasses
import json
import math
import sys
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Annotated, Any, Literal

import numpy as np
import tyro

from experiments._cli import command
from experiments.logs import read_rows, truncate_rows, write_rows
from masac_jax.config import PRESETS, TrainConfig, config_from_dict, config_to_dict

__all__ = ["RunOptions", "RunResult", "cli", "main", "parse", "run"]

PRESET_NAMES = tuple(sorted(PRESETS))


@dataclass(frozen=True)
class RunResult:
    """What a training run returns."""

    state: Any
    """The final ``TrainState``, every leaf ``[seeds, ...]``."""
    eval: dict[str, Any]
    """The contents of ``eval.json``."""
    out: Path
    """The run directory."""


@dataclass(frozen=True)
class RunOptions:
    """How the command runs the training program (not part of the program itself)."""

    preset: Literal[PRESET_NAMES] = "cpu"  # type: ignore[valid-type]
    """The TrainConfig preset that sets every field's default (with --resume: the run's own)."""
    seeds: int = 1
    """Seeds trained side by side in one vmapped program (seed s uses key PRNGKey(seed + s))."""
    alpha_inits: tuple[float, ...] = ()
    """Train every seed at each of these initial temperatures, all in the same vmapped program
    (the alpha-init ablation): member ``a * seeds + s`` has ``alpha_inits[a]`` and seed ``s``.
    Empty: the config's ``alpha_init`` only."""
    algo: str | None = None
    """Shorthand for --algorithm that also applies the learner's own defaults
    (``masac_jax.algos.LEARNER_DEFAULTS``, e.g. the attention critic of maac); later flags win."""
    out: Path | None = None
    """Run directory (default: runs/PRESET-TIMESTAMP; required with --resume or processes)."""
    resume: bool = False
    """Continue the run in --out from its newest readable checkpoint, with its config.json."""
    max_chunks: int | None = None
    """Stop after this many chunks in this invocation (resume later)."""
    progress: bool = True
    """Show a progress bar (env-steps/s, return, success)."""
    coordinator: str | None = None
    """HOST:PORT of process 0 of a multi-process run (jax.distributed)."""
    num_processes: int = 1
    """Processes of a multi-process run; each trains its share of the seeds."""
    process_id: int = 0
    """This process's index in a multi-process run, 0 .. num_processes - 1."""


@dataclass(frozen=True)
class _Args:
    run: Annotated[RunOptions, tyro.conf.arg(name="")]
    config: Annotated[TrainConfig, tyro.conf.arg(name="")]


def _stored_run(out: Path) -> dict[str, Any]:
    """The ``config.json`` of a run directory to resume."""
    path = out / "config.json"
    if not path.is_file():
        raise ValueError(
            f"--resume: {path} does not exist, so there is no run to resume (start one without "
            "--resume)"
        )
    try:
        meta = json.loads(path.read_text())
        config_from_dict(meta["config"])
    except (json.JSONDecodeError, KeyError, TypeError) as err:
        raise ValueError(f"--resume: {path} is not a run's config.json ({err!r})") from None
    return meta


def _newest_step(out: Path) -> int | None:
    """The newest checkpoint step in ``out`` (``None`` if it has none)."""
    from masac_jax.checkpoint import Checkpointer

    if not (out / "checkpoints").is_dir():
        return None
    with Checkpointer(out / "checkpoints") as ck:
        steps = ck.steps()
    return max(steps) if steps else None


def parse(argv: list[str]) -> tuple[RunOptions, TrainConfig]:
    """The run options and the config of a command line.

    Raises ``ValueError`` for ``--resume`` without ``--out``, a run directory without
    ``config.json``, a flag that changes the resumed run's config (naming the field; a later
    stage that begins after the newest checkpoint may be added), ``--seeds``
    below 1, and ``--num-processes`` above 1 without ``--out``.
    """
    from masac_jax.checkpoint import resume_mismatch

    pre = argparse.ArgumentParser(add_help=False, allow_abbrev=False)
    pre.add_argument("--preset", choices=PRESET_NAMES, default=None)
    pre.add_argument("--out", type=Path, default=None)
    pre.add_argument("--resume", action="store_true")
    pre.add_argument("--algo", default=None)
    known, _ = pre.parse_known_args(argv)
    stored = None
    if known.resume and not {"-h", "--help"} & set(argv):
        if known.out is None:
            raise ValueError("--resume needs --out RUN_DIR, the run directory to continue")
        stored = _stored_run(known.out)
        config = config_from_dict(stored["config"])
        preset = known.preset or stored.get("preset") or "cpu"
        defaults = RunOptions(
            preset=preset,
            seeds=int(stored.get("seeds", stored["num_seeds"])),
            alpha_inits=tuple(stored.get("alpha_inits") or ()),
        )
    else:
        preset = known.preset or "cpu"
        config, defaults = PRESETS[preset], RunOptions(preset=preset)
        if known.algo is not None:
            from masac_jax.algos import learner_config

            config = learner_config(config, known.algo)
    args = tyro.cli(
        _Args,
        default=_Args(defaults, config),
        args=argv,
        prog="python -m experiments.train",
        description=__doc__.split("\n\n")[0],
    )
    opts, config = args.run, args.config
    if opts.seeds < 1:
        raise ValueError(f"--seeds must be >= 1, got {opts.seeds}")
    if any(not (a > 0 and math.isfinite(a)) for a in opts.alpha_inits):
        raise ValueError(f"--alpha-inits must be positive, got {list(opts.alpha_inits)}")
    if stored is not None:
        diff = resume_mismatch(
            stored["config"], config_to_dict(config), _newest_step(known.out), source="config.json"
        )
        stored_seeds = int(stored.get("seeds", stored["num_seeds"]))
        if opts.seeds != stored_seeds:
            diff.append(f"seeds (config.json: {stored_seeds}, now: {opts.seeds})")
        if list(opts.alpha_inits) != list(stored.get("alpha_inits") or []):
            diff.append(
                f"alpha_inits (config.json: {stored.get('alpha_inits')}, "
                f"now: {list(opts.alpha_inits)})"
            )
        if known.preset and stored.get("preset") not in (None, known.preset):
            diff.append(f"preset (config.json: {stored['preset']!r}, now: {known.preset!r})")
        if diff:
            raise ValueError(
                f"--resume continues {known.out} with its own config.json; these flags change "
                f"it: {'; '.join(diff)}"
            )
    if opts.out is None:
        if opts.num_processes > 1:
            raise ValueError(
                "--out is required with --num-processes > 1 (every process must write the "
                "same run directory)"
            )
        opts = dataclasses.replace(
            opts, out=Path("runs") / f"{opts.preset}-{time.strftime('%Y%m%d-%H%M%S')}"
        )
    return opts, config


def _scalar_rows(metrics: dict[str, np.ndarray], chunk: int, steps_per_s: float, n: int):
    """One CSV row per seed; vector metrics (alpha, entropy) become one column per robot."""
    seeds = next(iter(metrics.values())).shape[0]
    rows = []
    for s in range(seeds):
        row: dict[str, Any] = {"chunk": chunk, "seed": s, "steps_per_s": round(steps_per_s, 1)}
        for k, v in metrics.items():
            v = np.asarray(v[s])
            if v.ndim == 0:
                row[k] = float(v)
            else:
                for i in range(v.shape[0]):
                    row[f"{k}_{i}"] = float(v[i])
        rows.append(row)
    return rows


def _reward_curve(csv_path: Path, png_path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    rows = read_rows(csv_path)
    if not rows:
        return
    seeds = sorted({int(r["seed"]) for r in rows})
    fig, axes = plt.subplots(1, 2, figsize=(10, 3.8))
    for ax, key, label in (
        (axes[0], "return", "mean episode team return"),
        (axes[1], "success", "training success rate"),
    ):
        curves = []
        for s in seeds:
            rs = [r for r in rows if int(r["seed"]) == s]
            x = np.array([float(r["env_steps"]) for r in rs])
            curves.append(np.array([float(r[key]) for r in rs]))
        m = min(len(c) for c in curves)
        y = np.stack([c[:m] for c in curves])
        ax.plot(x[:m], y.mean(0), label=f"mean over {len(seeds)} seed(s)")
        if len(seeds) > 1:
            ax.fill_between(x[:m], y.min(0), y.max(0), alpha=0.25, label="min-max over seeds")
        ax.set_xlabel("env steps per seed")
        ax.set_ylabel(label)
        ax.grid(alpha=0.3)
        ax.legend()
    fig.tight_layout()
    fig.savefig(png_path, dpi=120)
    plt.close(fig)


def _to_host(tree):
    import jax
    from jax.experimental import multihost_utils

    if jax.process_count() > 1:
        tree = multihost_utils.process_allgather(tree, tiled=True)
    return jax.tree.map(np.asarray, tree)


def run(
    config,
    seeds: int,
    out: Path,
    resume: bool = False,
    max_chunks: int | None = None,
    progress: bool = True,
    preset: str | None = None,
    alpha_inits: tuple[float, ...] = (),
) -> RunResult:
    """Trains ``seeds`` seeds of ``config`` (at each of ``alpha_inits``, if given) into ``out``
    (see the module docstring). The vmapped axis holds ``seeds * len(alpha_inits)`` *members*;
    ``config.json``'s ``num_seeds`` counts them (the index ``load_policy(seed=)`` takes).

    Raises ``ValueError`` when several processes share devices that the member count is not a
    multiple of (the members could not be split between them).
    """
    import jax
    import jax.numpy as jnp
    from jax.sharding import NamedSharding
    from jax.sharding import PartitionSpec as P
    from tqdm import tqdm

    from masac_jax.checkpoint import Checkpointer
    from masac_jax.train import make_train

    trainer = make_train(config)  # validates before tracing
    out = Path(out).absolute()
    cfg_dict = config_to_dict(config)
    alphas = [float(a) for a in alpha_inits] or [float(config.alpha_init)]
    members = seeds * len(alphas)
    meta = {
        "config": cfg_dict,
        "num_seeds": members,
        "seeds": seeds,
        "alpha_inits": [float(a) for a in alpha_inits] or None,
        "preset": preset,
    }
    lead = jax.process_index() == 0

    ndev = jax.device_count()
    if jax.process_count() > 1 and members % ndev:
        raise ValueError(
            f"--seeds {seeds} ({members} members) is not a multiple of the {ndev} devices of the "
            f"{jax.process_count()} processes, so the seeds cannot be split between them; pass "
            f"a multiple of {ndev}"
        )
    sharding = None
    if ndev > 1 and members % ndev:
        print(
            f"{members} members are not a multiple of the {ndev} devices: training on one device",
            file=sys.stderr,
        )
    elif ndev > 1:
        mesh = jax.make_mesh((ndev,), ("seed",), axis_types=(jax.sharding.AxisType.Auto,))
        sharding = NamedSharding(mesh, P("seed"))

    def place(x):
        x = np.asarray(x)
        if sharding is None:
            return jnp.asarray(x)
        return jax.make_array_from_callback(x.shape, sharding, lambda idx: x[idx])

    member_keys = [jax.random.PRNGKey(config.seed + s) for _ in alphas for s in range(seeds)]
    keys = place(np.stack([np.asarray(k) for k in member_keys]))
    hp = jax.tree.map(
        lambda v: place(np.full((members,), v, np.asarray(v).dtype)), config.default_hparams()
    )
    hp = hp.replace(alpha_init=place(np.repeat(np.asarray(alphas, np.float32), seeds)))
    vjit = (
        (lambda f: jax.jit(jax.vmap(f)))
        if sharding is None
        else (lambda f: jax.jit(jax.vmap(f), out_shardings=sharding))
    )
    init_fn, warm_fn = vjit(trainer.init), vjit(trainer.warmup)
    chunk_fn, eval_fn = vjit(trainer.chunk), vjit(trainer.evaluate)

    out.mkdir(parents=True, exist_ok=True)
    ckpt = Checkpointer(out / "checkpoints")
    csv_path = out / "metrics.csv"
    logs = (csv_path, out / "eval.csv")
    start_chunk = 0
    state = None
    if resume:
        abstract = jax.eval_shape(init_fn, keys, hp)
        if sharding is not None:
            abstract = jax.tree.map(
                lambda a: jax.ShapeDtypeStruct(a.shape, a.dtype, sharding=sharding), abstract
            )
        restored = ckpt.restore(abstract, meta, quarantine=True)
        if restored is None:
            print(f"no checkpoint in {out / 'checkpoints'}; starting fresh", file=sys.stderr)
        else:
            start_chunk, state = restored
            if lead:  # drop rows logged after the restored checkpoint
                for log in logs:
                    truncate_rows(log, start_chunk)
    if state is None:
        state = warm_fn(init_fn(keys, hp), hp)
        if lead:
            for log in logs:
                log.unlink(missing_ok=True)
    if lead:
        (out / "config.json").write_text(json.dumps(meta, indent=2))

    total = config.num_chunks
    stop = total if max_chunks is None else min(total, start_chunk + max_chunks)
    bar = tqdm(
        total=total,
        initial=start_chunk,
        disable=not (progress and lead),
        unit="chunk",
        dynamic_ncols=True,
    )
    last_eval: dict[str, np.ndarray] | None = None
    for c in range(start_chunk, stop):
        t0 = time.perf_counter()
        new_state, m = chunk_fn(state, hp)
        m = _to_host(m)
        dt = time.perf_counter() - t0
        bad = [k for k, v in m.items() if not np.all(np.isfinite(v))]
        if bad:
            raise FloatingPointError(
                f"non-finite training metrics {bad} in chunk {c}; stopped. The last good "
                f"checkpoint in {out / 'checkpoints'} (steps {ckpt.steps()}) is intact; "
                f"lower the learning rates or enable grad_clip and resume from it."
            )
        state = new_state
        steps_per_s = config.iters_per_chunk * config.env_steps_per_iter * members / dt
        if lead:
            write_rows(csv_path, _scalar_rows(m, c, steps_per_s, config.num_robots))
        bar.update(1)
        bar.set_postfix(
            steps_s=f"{steps_per_s:,.0f}",
            ret=f"{m['return'].mean():.2f}",
            succ=f"{m['success'].mean():.2f}",
            coll=f"{m['collision_episodes'].mean():.2f}",
        )
        done = c + 1
        if done % config.eval_every_chunks == 0 or done == total or done == stop:
            last_eval = _to_host(eval_fn(state))
            safe = last_eval["success"].mean() - last_eval["collision_episode"].mean()
            ckpt.save(done, state, meta, {"eval_score": float(safe)})
            if lead:
                ev_rows = _scalar_rows(last_eval, c, steps_per_s, config.num_robots)
                for r in ev_rows:
                    r["env_steps"] = float(m["env_steps"][r["seed"]])
                    r.pop("steps_per_s")
                write_rows(out / "eval.csv", ev_rows)
    bar.close()
    ckpt.close()
    if last_eval is None:
        last_eval = _to_host(eval_fn(state))
    result = _eval_summary(last_eval, config, int(min(stop, total)))
    if lead:
        (out / "eval.json").write_text(json.dumps(result, indent=2))
        _reward_curve(csv_path, out / "reward_curve.png")
    return RunResult(state=state, eval=result, out=out)


def _eval_summary(ev: dict[str, np.ndarray], config, chunks: int) -> dict[str, Any]:
    per_seed = {k: np.asarray(v).tolist() for k, v in ev.items()}
    best = int(np.argmax(np.asarray(ev["success"]) - np.asarray(ev["collision_episode"])))
    summary = {k: {"mean": float(np.mean(v)), "std": float(np.std(v))} for k, v in ev.items()}
    return {
        "episodes_per_seed": config.eval_episodes,
        "scenario": "random",
        "chunks": chunks,
        "env_steps_per_seed": config.warmup_iters * config.env_steps_per_iter
        + chunks * config.iters_per_chunk * config.env_steps_per_iter,
        "per_seed": per_seed,
        "summary": summary,
        "best_seed": best,
        "metric_notes": "success: all robots within goal_radius at some step of 50; "
        "collision_episode: share of episodes with any pair closer than safe_distance; "
        "collisions: total pair-steps in collision over all episodes.",
        "finite": bool(all(math.isfinite(x) for v in per_seed.values() for x in np.ravel(v))),
    }


def main(argv: list[str] | None = None) -> RunResult:
    opts, config = parse(sys.argv[1:] if argv is None else list(argv))
    if opts.coordinator is not None or opts.num_processes > 1:
        import jax

        jax.config.update("jax_cpu_collectives_implementation", "gloo")
        jax.distributed.initialize(
            coordinator_address=opts.coordinator,
            num_processes=opts.num_processes,
            process_id=opts.process_id,
        )
    res = run(
        config,
        opts.seeds,
        opts.out,
        opts.resume,
        opts.max_chunks,
        progress=opts.progress,
        preset=opts.preset,
        alpha_inits=opts.alpha_inits,
    )
    s = res.eval["summary"]
    print(
        f"eval on {config.eval_episodes} held-out scenes, {opts.seeds} seed(s): "
        f"success {s['success']['mean']:.3f} +- {s['success']['std']:.3f}, "
        f"collision episodes {s['collision_episode']['mean']:.3f}; wrote {res.out}"
    )
    return res


cli = command(main)


if __name__ == "__main__":
    cli()
