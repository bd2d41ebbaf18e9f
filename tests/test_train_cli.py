"""The multi-seed training script: outputs, exact resume, checkpoint safety, sharding, processes."""

from __future__ import annotations

import json
import os
import shutil
import socket
import subprocess
import sys
from pathlib import Path

import jax
import numpy as np
import pytest

from experiments import train as train_cli
from masac_jax.policy import load_policy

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


def _cli(out: Path, *extra: str, seeds: int = 2):
    return train_cli.main(
        [
            "--preset",
            "cpu",
            "--seeds",
            str(seeds),
            "--out",
            str(out),
            "--no-progress",
            *TINY_ARGS,
            *extra,
        ]
    )


def _actors(out: Path, seeds: int):
    return [load_policy(out, seed=s).actor_params for s in range(seeds)]


def _same(a, b, atol=0.0) -> bool:
    return all(jax.tree.leaves(jax.tree.map(lambda x, y: np.allclose(x, y, atol=atol), a, b)))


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
    assert sorted(int(p.name) for p in (part / "checkpoints").iterdir() if p.name.isdigit()) == [
        1,
        2,
    ]
    _cli(part, "--resume")
    for a, b in zip(_actors(out, 2), _actors(part, 2), strict=True):
        assert _same(a, b)
    rows = (part / "metrics.csv").read_text().splitlines()
    assert len(rows) == 1 + 4 * 2  # no duplicated chunks after resume


def test_resume_rejects_other_config(straight_run, tmp_path):
    out, _ = straight_run
    other = tmp_path / "other"
    shutil.copytree(out, other)
    with pytest.raises(ValueError, match=r"batch_size \(checkpoint: 32, now: 16\)"):
        _cli(other, "--resume", "--batch-size", "16")


def test_corrupt_latest_checkpoint_falls_back(straight_run, tmp_path):
    out, _ = straight_run
    bad = tmp_path / "bad"
    shutil.copytree(out, bad)
    latest = max(int(p.name) for p in (bad / "checkpoints").iterdir() if p.name.isdigit())
    for f in (bad / "checkpoints" / str(latest) / "state").rglob("*"):
        if f.is_file():
            f.write_bytes(b"garbage")
    with pytest.warns(UserWarning, match=f"checkpoint {latest} .* falling back"):
        pol = load_policy(bad, seed=0)
    assert pol.info["chunk"] < latest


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


def _subprocess_env(devices: int) -> dict[str, str]:
    env = dict(os.environ)
    env["XLA_FLAGS"] = f"--xla_force_host_platform_device_count={devices}"
    env["JAX_PLATFORMS"] = "cpu"
    env["PYTHONWARNINGS"] = "ignore"
    return env


def test_sharded_over_four_devices_equals_single_device(tmp_path):
    one = tmp_path / "one"
    _cli(one, seeds=4)
    four = tmp_path / "four"
    cmd = [
        sys.executable,
        "-m",
        "experiments.train",
        "--preset",
        "cpu",
        "--seeds",
        "4",
        "--out",
        str(four),
        "--no-progress",
        *TINY_ARGS,
    ]
    probe = "import jax; print(jax.device_count())"
    got = subprocess.run(
        [sys.executable, "-c", probe],
        env=_subprocess_env(4),
        cwd=ROOT,
        capture_output=True,
        text=True,
        check=True,
    )
    assert got.stdout.strip() == "4"
    subprocess.run(cmd, env=_subprocess_env(4), cwd=ROOT, check=True, capture_output=True)
    for a, b in zip(_actors(one, 4), _actors(four, 4), strict=True):
        assert _same(a, b, atol=1e-5)


def _free_port() -> int:
    with socket.socket() as s:
        s.bind(("127.0.0.1", 0))
        return s.getsockname()[1]


def test_two_processes_equal_one(tmp_path):
    single = tmp_path / "single"
    _cli(single, seeds=2)
    multi = tmp_path / "multi"
    port = _free_port()
    procs = [
        subprocess.Popen(
            [
                sys.executable,
                "-m",
                "experiments.train",
                "--preset",
                "cpu",
                "--seeds",
                "2",
                "--out",
                str(multi),
                "--no-progress",
                "--coordinator",
                f"127.0.0.1:{port}",
                "--num-processes",
                "2",
                "--process-id",
                str(i),
                *TINY_ARGS,
            ],
            env=_subprocess_env(1),
            cwd=ROOT,
            stdout=subprocess.PIPE,
            stderr=subprocess.STDOUT,
            text=True,
        )
        for i in range(2)
    ]
    outs = [p.communicate(timeout=300)[0] for p in procs]
    assert all(p.returncode == 0 for p in procs), outs
    a = json.loads((single / "eval.json").read_text())["per_seed"]
    b = json.loads((multi / "eval.json").read_text())["per_seed"]
    # Each process compiles its own program, so float reassociation may differ slightly.
    for k in a:
        assert np.allclose(a[k], b[k], atol=1e-3), k
    for x, y in zip(_actors(single, 2), _actors(multi, 2), strict=True):
        assert _same(x, y, atol=1e-3)
