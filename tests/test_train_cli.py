"""The multi-seed training script: outputs, exact resume (also past a corrupt checkpoint), the
command line (every field a flag, no abbreviations, resume from the run's own config), checkpoint
safety, sharding and processes."""

from __future__ import annotations

import dataclasses
import json
import math
import os
import re
import shutil
import socket
import subprocess
import sys
import typing
from pathlib import Path

import chex
import jax
import numpy as np
import pytest

from experiments import train as train_cli
from masac_jax.config import PRESETS
from masac_jax.policy import load_policies, load_policy

ROOT = Path(__file__).resolve().parents[1]
TINY_ARGS = [
    "--num-envs",
    "4",
    "--total-env-steps",
    "224",
    "--warmup-env-steps",
    "64",
    "--iters-per-chunk",
    "10",
    "--buffer-size",
    "512",
    "--batch-size",
    "32",
    "--actor-hidden",
    "16",
    "--critic-hidden",
    "16",
    "16",
    "--eval-episodes",
    "4",
    "--eval-every-chunks",
    "1",
]  # 4 chunks of 10 iterations


def _args(out: Path, *extra: str, seeds: int = 2) -> list[str]:
    """The tiny run's command line (after ``python -m experiments.train``)."""
    return ["--preset", "cpu", "--seeds", str(seeds), "--out", str(out), "--no-progress"] + [
        *TINY_ARGS,
        *extra,
    ]


TRAIN = [sys.executable, "-m", "experiments.train"]


def _cli(out: Path, *extra: str, seeds: int = 2):
    return train_cli.main(_args(out, *extra, seeds=seeds))


def _actors(out: Path, seeds: int):
    return [load_policy(out, seed=s).actor_params for s in range(seeds)]


def _identical(a, b) -> bool:
    return all(jax.tree.leaves(jax.tree.map(np.array_equal, a, b)))


def _close(a, b, atol: float) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: np.allclose(x, y, atol=atol), a, b)))


def _steps(out: Path) -> list[int]:
    return sorted(int(p.name) for p in (out / "checkpoints").iterdir() if p.name.isdigit())


@pytest.fixture(scope="module")
def straight_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("runs") / "straight"
    res = _cli(out)
    return out, res


def test_outputs_written(straight_run):
    out, res = straight_run
    for name in ("config.json", "metrics.csv", "eval.csv", "eval.json", "reward_curve.png"):
        assert (out / name).exists(), name
    ev = json.loads((out / "eval.json").read_text())
    assert len(ev["per_seed"]["success"]) == 2 and ev["finite"]
    header = (out / "metrics.csv").read_text().splitlines()[0].split(",")
    for col in (
        "env_steps",
        "updates",
        "return",
        "success",
        "collision_episodes",
        "alpha_0",
        "alpha_2",
        "critic_loss",
        "actor_loss",
        "steps_per_s",
        "seed",
    ):
        assert col in header, col
    assert len((out / "metrics.csv").read_text().splitlines()) == 1 + 4 * 2
    assert (out / "reward_curve.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_killed_and_resumed_equals_uninterrupted(straight_run, tmp_path):
    out, _ = straight_run
    part = tmp_path / "part"
    _cli(part, "--max-chunks", "2")  # "killed" after 2 of 4 chunks
    assert _steps(part) == [1, 2]
    # The run directory's config.json is the config: no preset or field flags needed.
    train_cli.main(["--resume", "--out", str(part), "--no-progress"])
    for a, b in zip(_actors(out, 2), _actors(part, 2), strict=True):
        assert _identical(a, b)
    rows = (part / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 * 2  # no duplicated chunks after resume


def test_resume_accepts_a_run_written_before_later_fields_existed(straight_run, tmp_path):
    """A run directory whose ``config.json`` lacks fields added since (here the learning-rate
    schedule and the mirror scenes, whose defaults are the older behaviour) resumes, and equals
    the uninterrupted run; a field that really differs is still refused."""
    out, _ = straight_run
    part = tmp_path / "old"
    _cli(part, "--max-chunks", "2")
    path = part / "config.json"
    meta = json.loads(path.read_text())
    del meta["config"]["lr_final_fraction"], meta["config"]["env"]["mirror_fraction"]
    path.write_text(json.dumps(meta))
    with pytest.raises(ValueError, match=r"lr_final_fraction \(config.json: 1.0, now: 0.5\)"):
        train_cli.main(["--resume", "--out", str(part), "--lr-final-fraction", "0.5"])
    train_cli.main(["--resume", "--out", str(part), "--no-progress"])
    for a, b in zip(_actors(out, 2), _actors(part, 2), strict=True):
        assert _identical(a, b)


def test_selection_after_a_chunk_chooses_only_among_later_checkpoints(straight_run, tmp_path):
    """``select_on_validation(run, after)`` (``compare_validation --after``) picks among the
    checkpoints past ``after`` only, the part a continued run added."""
    from experiments import compare_validation
    from experiments.export_policy import select_on_validation
    from masac_jax.checkpoint import Checkpointer

    run_dir, _ = straight_run
    with Checkpointer(run_dir / "checkpoints") as ck:
        kept = ck.steps()
    assert len(kept) >= 2
    assert select_on_validation(run_dir, kept[-2])[0] == kept[-1]
    assert select_on_validation(run_dir, 0)[0] in kept
    with pytest.raises(FileNotFoundError, match="no checkpoints"):
        select_on_validation(run_dir, kept[-1])
    with pytest.raises(ValueError, match="after must be an int >= 0"):
        select_on_validation(run_dir, -1)
    out = tmp_path / "v.json"
    args = [str(run_dir), "--out", str(out), "--cases", "random3=2", "--after", str(kept[-2])]
    doc = compare_validation.main(args)
    assert list(doc["policies"])[0].endswith(f"checkpoint chunk {kept[-1]}")
    assert f"past chunk {kept[-2]}" in doc["what"]


def test_selection_gate_takes_the_next_seed_at_the_same_checkpoint_or_refuses(straight_run):
    """``select_on_validation(run, gate=...)``: the checkpoint stays the one the mean over seeds
    chose; the seed is the best there that the gate passes, tried in validation order; none
    passing raises, naming the checkpoint."""
    from experiments.export_policy import select_on_validation

    run_dir, _ = straight_run
    step, best = select_on_validation(run_dir)
    tried = []

    def not_the_best(pol):
        tried.append(pol.info["seed"])
        return pol.info["seed"] != best

    assert select_on_validation(run_dir, gate=not_the_best) == (step, 1 - best)
    assert tried == [best, 1 - best]
    with pytest.raises(ValueError, match=rf"validation-chosen checkpoint \(chunk {step}\)"):
        select_on_validation(run_dir, gate=lambda pol: False)


def test_demo_gate_passes_the_shipped_policy_and_refuses_an_untrained_one(straight_run, tmp_path):
    """``passes_demo`` is the demo's own front-end check (every robot of the crossing scene
    arrives, no collision): the shipped policy passes, the tiny run's policy does not, so
    ``export_policy`` without ``--seed``/``--step`` refuses the tiny run before writing."""
    from experiments import export_policy
    from masac_jax.policy import load_pretrained

    run_dir, _ = straight_run
    assert export_policy.passes_demo(load_pretrained())
    # the shipped baselines, chosen without the gate (docs/training.md, "The shipped policy")
    got = {
        name: export_policy.passes_demo(load_pretrained(name))
        for name in ("maddpg", "matd3", "maac")
    }
    assert got == {"maddpg": False, "matd3": False, "maac": True}
    assert not export_policy.passes_demo(load_policy(run_dir, 0))
    with pytest.raises(ValueError, match="passes the gate passes_demo"):
        export_policy.main([str(run_dir), "--out", str(tmp_path / "p")])
    assert not (tmp_path / "p").exists()


def test_resume_past_a_corrupt_checkpoint_completes_bit_identical(straight_run, tmp_path):
    """Stopped after 3 checkpoints, the newest truncated: resume falls back to step 2, moves step
    3 aside for inspection, trains chunks 3 and 4 again (writing step 3 anew) and ends with the
    uninterrupted run's parameters and evaluation, bit for bit."""
    out, _ = straight_run
    part = tmp_path / "part"
    _cli(part, "--max-chunks", "3")
    assert _steps(part) == [1, 2, 3]
    files = [f for f in (part / "checkpoints" / "3").rglob("*") if f.is_file()]
    for f in files:
        f.write_bytes(f.read_bytes()[: len(f.read_bytes()) // 2])
    with pytest.warns(UserWarning, match="checkpoint 3 .* moved to unreadable-step-3; falling"):
        train_cli.main(["--resume", "--out", str(part), "--no-progress"])
    aside = part / "checkpoints" / "unreadable-step-3"
    assert sorted(f.relative_to(aside) for f in aside.rglob("*") if f.is_file()) == sorted(
        f.relative_to(part / "checkpoints" / "3") for f in files
    )
    assert 3 in _steps(part) and 4 in _steps(part)
    for a, b in zip(_actors(out, 2), _actors(part, 2), strict=True):
        assert _identical(a, b)
    ev_a = json.loads((out / "eval.json").read_text())["per_seed"]
    ev_b = json.loads((part / "eval.json").read_text())["per_seed"]
    assert ev_a == ev_b
    assert len((part / "metrics.csv").read_text().splitlines()) == 1 + 4 * 2


def test_resume_rejects_a_flag_that_changes_the_config(straight_run, tmp_path):
    out, _ = straight_run
    other = tmp_path / "other"
    shutil.copytree(out, other)
    with pytest.raises(ValueError, match=r"batch_size \(config.json: 32, now: 16\)"):
        _cli(other, "--resume", "--batch-size", "16")
    with pytest.raises(ValueError, match=r"seeds \(config.json: 2, now: 3\)"):
        _cli(other, "--resume", seeds=3)
    with pytest.raises(ValueError, match=r"preset \(config.json: 'cpu', now: 'paper'\)"):
        train_cli.parse(["--resume", "--out", str(other), "--preset", "paper"])
    # A resumable field may change.
    opts, config = train_cli.parse(["--resume", "--out", str(other), "--eval-every-chunks", "2"])
    assert config.eval_every_chunks == 2 and opts.seeds == 2 and config.batch_size == 32


def test_resume_needs_an_existing_run_dir(tmp_path):
    with pytest.raises(ValueError, match="--resume needs --out RUN_DIR"):
        train_cli.parse(["--resume"])
    with pytest.raises(ValueError, match=r"config\.json does not exist"):
        train_cli.parse(["--resume", "--out", str(tmp_path / "none")])
    with pytest.raises(SystemExit, match="^error: --resume needs --out"):
        train_cli.cli(["--resume"])


def test_corrupt_latest_checkpoint_falls_back_without_moving_it(straight_run, tmp_path):
    """Reading a run (load_policy) skips an unreadable newest step and leaves it in place."""
    out, _ = straight_run
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    latest = _steps(bad)[-1]
    for f in (bad / "checkpoints" / str(latest) / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match=f"checkpoint {latest} .* falling back"):
        pol = load_policy(bad, seed=0)
    assert pol.info["chunk"] < latest
    assert _steps(bad)[-1] == latest


def test_non_finite_loss_stops_and_keeps_last_checkpoint(tmp_path, monkeypatch):
    import jax.numpy as jnp

    import masac_jax.train as mt

    out = tmp_path / "nan"
    _cli(out, "--max-chunks", "1")
    before = sorted(p.name for p in (out / "checkpoints").iterdir())
    real = mt.make_train

    def poisoned(config):  # the loss turns NaN in the next chunk
        t = real(config)

        def chunk(ts, hp):
            ts, m = t.chunk(ts, hp)
            return ts, {**m, "critic_loss": m["critic_loss"] * jnp.nan}

        return t._replace(chunk=chunk)

    monkeypatch.setattr(mt, "make_train", poisoned)
    with pytest.raises(FloatingPointError, match=r"non-finite training metrics \['critic_loss'\]"):
        _cli(out, "--resume")
    assert sorted(p.name for p in (out / "checkpoints").iterdir()) == before
    monkeypatch.setattr(mt, "make_train", real)
    assert load_policy(out, seed=0).info["chunk"] == 1


def test_missing_run_dir_and_bad_seed(straight_run, tmp_path):
    out, _ = straight_run
    with pytest.raises(FileNotFoundError, match="no config.json"):
        load_policy(tmp_path)
    (tmp_path / "config.json").write_text((out / "config.json").read_text())
    with pytest.raises(FileNotFoundError, match="no checkpoints"):
        load_policy(tmp_path)
    with pytest.raises(ValueError, match=r"seed must be in \[0, 2\)"):
        load_policy(out, seed=5)


def test_load_policies_is_every_seed_from_one_restore(straight_run):
    out, _ = straight_run
    both = load_policies(out)
    assert [p.info["seed"] for p in both] == [0, 1]
    for seed, pol in enumerate(both):
        one = load_policy(out, seed=seed)
        assert pol.info == one.info
        chex.assert_trees_all_equal(pol.actor_params, one.actor_params)
    assert not np.array_equal(
        jax.tree.leaves(both[0].actor_params)[0], jax.tree.leaves(both[1].actor_params)[0]
    )  # different seeds really differ


def _flag_values(obj, prefix: str = ""):
    """``(flag args, dotted field name, expected value)`` setting every field of the config
    ``obj`` (nested dataclasses included) to a value other than its default."""
    hints = typing.get_type_hints(type(obj))
    for f in dataclasses.fields(obj):
        value, flag = getattr(obj, f.name), f"--{prefix}{f.name.replace('_', '-')}"
        name = f"{prefix}{f.name}"
        if dataclasses.is_dataclass(value):
            yield from _flag_values(value, prefix=f"{name}.")
        elif isinstance(value, bool):
            no = f"--{prefix}no-{f.name.replace('_', '-')}"
            yield [no if value else flag], name, not value
        elif typing.get_origin(hints[f.name]) is typing.Literal:
            other = next(c for c in typing.get_args(hints[f.name]) if c != value)
            yield [flag, other], name, other
        elif isinstance(value, int):
            yield [flag, str(value + 1)], name, value + 1
        elif isinstance(value, float):
            new = 1.5 if not math.isfinite(value) else value + 0.5
            yield [flag, repr(new)], name, new
        elif isinstance(value, tuple) and value and isinstance(value[0], str):
            yield [flag, "random12", "crossing"], name, ("random12", "crossing")
        elif isinstance(value, tuple):
            yield [flag, "7", "9"], name, (7, 9)
        elif value is None:
            yield [flag, "1.5"], name, 1.5
        else:
            raise AssertionError(f"no test value for {name} = {value!r}")


def test_every_config_field_is_settable_from_the_command_line():
    cases = list(_flag_values(PRESETS["cpu"]))
    assert len(cases) > 40
    for args, name, want in cases:
        _, config = train_cli.parse(["--preset", "cpu", *args])
        got = config
        for part in name.split("."):
            got = getattr(got, part)
        assert got == pytest.approx(want) if isinstance(want, float) else got == want, name


def test_flags_are_never_abbreviated():
    opts, config = train_cli.parse(["--seed", "7"])
    assert config.seed == 7 and opts.seeds == 1  # not --seeds 7
    for args in (["--num", "2"], ["--see", "2"], ["--pre", "paper"], ["--resu"]):
        with pytest.raises(SystemExit):
            train_cli.parse(args)


def test_help_prints_one_usage_with_every_run_option_explained(capsys, monkeypatch):
    import ast
    import inspect

    monkeypatch.setenv("COLUMNS", "200")
    with pytest.raises(SystemExit) as exit_:
        train_cli.main(["--help"])
    assert exit_.value.code == 0
    text = re.sub(r"[│\s]+", " ", capsys.readouterr().out)
    assert text.count("usage:") == 1
    body = ast.parse(inspect.getsource(train_cli.RunOptions)).body[0].body
    docs = {
        a.target.id: b.value.value
        for a, b in zip(body, body[1:], strict=False)
        if isinstance(a, ast.AnnAssign) and isinstance(b, ast.Expr)
    }
    assert set(docs) == {f.name for f in dataclasses.fields(train_cli.RunOptions)}
    for name, doc in docs.items():
        flag = "--" + name.replace("_", "-")
        assert re.search(re.escape(flag) + "[ ,]", text), name
        assert " ".join(doc.split()[:3]) in text, name


def test_several_processes_need_an_explicit_out():
    with pytest.raises(ValueError, match="--out is required with --num-processes > 1"):
        train_cli.parse(["--num-processes", "2", "--process-id", "0"])


def test_export_policy_requires_out(straight_run, capsys):
    from experiments import export_policy

    out, _ = straight_run
    with pytest.raises(SystemExit) as exit_:
        export_policy.main([str(out)])
    assert exit_.value.code == 2
    assert "--out" in capsys.readouterr().err


def _subprocess_env(devices: int) -> dict[str, str]:
    env = dict(os.environ)
    flags = env.get("XLA_FLAGS", "") + f" --xla_force_host_platform_device_count={devices}"
    env["XLA_FLAGS"] = flags.strip()
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONWARNINGS"] = "ignore"
    return env


@pytest.fixture(scope="module")
def two_devices(tmp_path_factory) -> Path:
    """The tiny run of 2 seeds in one process with 2 simulated CPU devices, one seed each."""
    probe = "import jax; print(jax.device_count())"
    got = subprocess.run(
        [sys.executable, "-c", probe],
        env=_subprocess_env(2),
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    assert got.stdout.strip() == "2"
    out = tmp_path_factory.mktemp("runs") / "two"
    subprocess.run(
        TRAIN + _args(out, seeds=2),
        env=_subprocess_env(2),
        cwd=ROOT,
        check=True,
        capture_output=True,
    )
    return out


def test_sharded_over_two_devices_equals_single_device(two_devices, straight_run):
    """One device runs the 2 seeds as one batch (the straight run), two devices one seed each:
    XLA may order the batched float operations differently, hence the tolerance. Adam's
    normalized step can turn a rounding-level gradient difference on a weight whose gradient is
    near zero into up to one learning rate per update (measured: 3.6e-5 after the tiny run's 40
    updates at the discount 0.99), so the tolerance is one step at the run's own actor rate (from
    its ``config.json``); a wrong sharding (seeds swapped, keys mixed) moves the weights by
    tenths."""
    one = _actors(straight_run[0], 2)
    step = json.loads((two_devices / "config.json").read_text())["config"]["lr_actor"]
    for a, b in zip(one, _actors(two_devices, 2), strict=True):
        assert _close(a, b, atol=step)
    assert not _close(*one, atol=100 * step)  # the two seeds really differ


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def _processes(out: Path, seeds: int, timeout: float = 300) -> list[tuple[int, str]]:
    """``(returncode, output)`` of two local processes joined into one run (one device each)."""
    port = _free_port()
    procs = [
        subprocess.Popen(
            TRAIN
            + _args(out, "--coordinator", f"127.0.0.1:{port}", "--num-processes", "2", seeds=seeds)
            + ["--process-id", str(i)],
            env=_subprocess_env(1),
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    outputs = [p.communicate(timeout=timeout)[0] for p in procs]
    return [(p.returncode, out) for p, out in zip(procs, outputs, strict=True)]


def test_two_processes_equal_one_process_with_one_device_per_seed(two_devices, tmp_path):
    """Two processes with one device each run the same partitioned per-device program (one seed
    per device) as one process with two devices: identical parameters and evaluations, and the
    logs hold each seed once."""
    multi = tmp_path / "multi"
    runs = _processes(multi, seeds=2)
    assert all(code == 0 for code, _ in runs), runs
    a = json.loads((two_devices / "eval.json").read_text())["per_seed"]
    b = json.loads((multi / "eval.json").read_text())["per_seed"]
    assert a == b
    for x, y in zip(_actors(two_devices, 2), _actors(multi, 2), strict=True):
        assert _identical(x, y)
    rows = (multi / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 * 2


def test_two_processes_refuse_seeds_they_cannot_split(tmp_path):
    runs = _processes(tmp_path / "odd", seeds=3, timeout=120)
    for code, output in runs:
        assert code != 0
        assert (
            "--seeds 3 (3 members) is not a multiple of the 2 devices of the 2 processes" in output
        )
    assert not (tmp_path / "odd" / "metrics.csv").exists()


def test_alpha_inits_train_every_seed_at_every_temperature_in_one_run(tmp_path):
    """``--alpha-inits`` puts alphas x seeds members on the vmapped axis, alpha-major; each
    member starts from its seed's networks and its own temperature, and resumes as one run."""
    out = tmp_path / "ablation"
    res = _cli(out, "--alpha-inits", "0.01", "0.2", seeds=2)
    meta = json.loads((out / "config.json").read_text())
    assert meta["num_seeds"] == 4 and meta["seeds"] == 2 and meta["alpha_inits"] == [0.01, 0.2]
    log_alpha = np.asarray(res.state.algo.log_alpha)  # [4, N]
    assert log_alpha.shape[0] == 4
    # members 0 and 2 share seed 0; member 2 started at 20x the temperature
    start = [load_policy(out, seed=m) for m in range(4)]
    assert not _identical(start[0].actor_params, start[2].actor_params)  # trained differently
    assert np.all(log_alpha[2] > log_alpha[0])
    with pytest.raises(ValueError, match=r"alpha_inits \(config.json: \[0.01, 0.2\]"):
        train_cli.parse(["--resume", "--out", str(out), "--alpha-inits", "0.05"])
    with pytest.raises(ValueError, match="--alpha-inits must be positive"):
        train_cli.parse(["--out", str(out), "--alpha-inits", "0.0"])


def test_algo_picks_the_learner_and_its_defaults():
    _, cfg = train_cli.parse(["--algo", "maac", "--out", "x"])
    assert cfg.algorithm == "maac" and cfg.critic == "attention"
    _, cfg = train_cli.parse(["--algo", "matd3", "--out", "x"])
    assert cfg.algorithm == "matd3" and cfg.critic == "knn"
    with pytest.raises(ValueError, match=r"unknown algorithm 'qmix'; valid: \['maac', 'maddpg'"):
        train_cli.parse(["--algo", "qmix", "--out", "x"])
