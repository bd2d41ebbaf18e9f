"""experiments.evaluate (Table III, Fig. 6/7, Table V) and the alpha-init ablation notebook."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from envs import EnvParams, obs_dim
from experiments import evaluate as ev
from masac_jax.networks import Actor
from masac_jax.policy import Policy

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "experiments" / "alpha_ablation.ipynb"
OBS = {
    "num_neighbors": 2,
    "index_slots": 3,
    "observe_neighbor_velocity": True,
    "sensing_radius": float("inf"),
    "safe_distance": 0.3,
}
# The quick run below skips a few parts to stay fast (each costs compile time, not new code):
# ORCA with WORLD_TUNED (the same controller, other settings), the one_sided scene (Fig. 7's
# code path is exercised by bilateral) and two of the four back-ends.
METHODS = "masac,orca,maddpg,matd3,maac"
SCENES = "bilateral"
BACKENDS = "polyline,min_snap_corridor"


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory) -> Path:
    """An untrained 3-actor policy saved with Policy.save."""
    actor = Actor((16, 16))
    keys = jax.random.split(jax.random.PRNGKey(0), 3)
    params = jax.vmap(actor.init, (0, None))(keys, jnp.zeros(obs_dim(EnvParams(**OBS))))
    return Policy(params, (16, 16), OBS).save(tmp_path_factory.mktemp("policy") / "tiny")


def _tiny_config():
    from masac_jax.config import PRESETS

    return dataclasses.replace(
        PRESETS["cpu"],
        num_envs=2,
        warmup_env_steps=32,
        total_env_steps=64,
        iters_per_chunk=2,
        buffer_size=64,
        batch_size=16,
        actor_hidden=(8,),
        critic_hidden=(8,),
        eval_episodes=2,
    )


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A 2-seed training run directory with one checkpoint of freshly initialized state (the
    layout experiments.train writes, without the training)."""
    from masac_jax.checkpoint import Checkpointer
    from masac_jax.config import config_to_dict
    from masac_jax.train import make_train

    config = _tiny_config()
    trainer = make_train(config)
    seeds = 2
    keys = jnp.stack([jax.random.PRNGKey(s) for s in range(seeds)])
    hp = jax.tree.map(lambda v: jnp.full((seeds,), v), config.default_hparams())
    state = jax.jit(jax.vmap(trainer.init))(keys, hp)
    out = tmp_path_factory.mktemp("runs") / "tiny-run"
    meta = {"config": config_to_dict(config), "num_seeds": seeds}
    with Checkpointer(out / "checkpoints") as ck:
        ck.save(1, state, meta, {"eval_success": 0.0})
    (out / "config.json").write_text(json.dumps(meta))
    return out


@pytest.fixture(scope="module")
def quick(policy_dir, run_dir, tmp_path_factory):
    out = tmp_path_factory.mktemp("eval")
    res = ev.main(
        [
            "--quick",
            "--policy-dir",
            str(policy_dir),
            "--runs",
            str(run_dir),
            "--out",
            str(out),
            "--methods",
            METHODS,
            "--scenes",
            SCENES,
            "--backends",
            BACKENDS,
            "--no-progress",
        ]
    )
    return out, res


def test_quick_run_writes_tables_json_and_figures(quick):
    out, res = quick
    from PIL import Image

    for name in ("fig6_crossing.png", "fig7_generalization.png"):
        with Image.open(out / name) as im:
            im.load()  # decodes the whole image
            assert im.size[0] > 800 and im.size[1] > 300
    data = json.loads((out / "results.json").read_text())
    assert set(data) == {"settings", "table3", "fig6", "scenes", "table5"}
    assert data["settings"]["episodes"] == ev.QUICK["episodes"]
    rows = data["table3"]["rows"]
    assert list(rows) == METHODS.split(",")
    for m in ("maddpg", "matd3", "maac"):
        assert rows[m]["not_implemented"] and rows[m]["metrics"] is None
    for m in ("masac", "orca"):
        met = rows[m]["metrics"]
        assert set(met) >= {
            "total_distance",
            "total_time",
            "total_reward",
            "collisions",
            "collision_episodes",
            "success",
            "min_distance",
        }
        assert 0.0 <= met["success"] <= 1.0
        # No controller beats the dominant-axis bound of the physical reference.
        assert met["total_time"] >= data["table3"]["reference"]["axis_bound_time"] - 1e-6
    ref = data["table3"]["reference"]
    assert ref["axis_bound_time"] <= ref["total_time"] <= ref["total_time_uncapped"]
    run = data["table3"]["run"]
    assert run["seeds"] == 2 and len(run["per_seed"]) == 2
    assert set(run["spread"]["success"]) == {"mean", "std", "min", "max"}
    assert set(data["scenes"]) == {"bilateral"}
    assert data["scenes"]["bilateral"]["num_robots"] == 12
    assert set(data["scenes"]["bilateral"]["methods"]) == {"masac", "orca"}
    assert data["fig6"]["name"] == "crossing"
    t5 = data["table5"]["backends"]
    assert list(t5) == BACKENDS.split(",")
    assert t5["min_snap_corridor"]["random"]["trajectories"] == 3 * ev.QUICK["table5_scenes"]

    md = (out / "tables.md").read_text()
    for text in (
        "| MASAC (tiny) |",
        "| ORCA (RVO2 defaults, perfect sensing) |",
        "| MADDPG | not implemented yet |",
        "| MATD3 | not implemented yet |",
        "| MAAC | not implemented yet |",
        "| Physical reference: straight line at full acceleration",
        "mean ± std over 2 seed(s)",
        "### Scene crossing: 3 robots",
        "### Scene bilateral: 12 robots, arena half-size 0.8",
        "| Original waypoints (polyline) |",
        "| Ours (minimal snap + safety zone) |",
        "0.40 m/s",
    ):
        assert text in md, text
    assert not re.search(r"\bnan\b", md, re.IGNORECASE)


def test_reference_matches_the_world():
    """The closed-form straight-line times equal a rollout of that drive in the world."""
    from masac_jax.evaluate import episode_metrics, eval_scenes, rollout

    params = EnvParams(num_robots=3, episode_length=80)
    starts, goals = eval_scenes(params, 16)
    ref = ev.straight_line_reference(starts, goals, params)

    def straight(key, obs, state):
        d = state.goal - state.pos
        return d / jnp.maximum(jnp.abs(d).max(-1, keepdims=True), 1e-9)

    @jax.jit
    def times(s, g):
        r = jax.vmap(lambda s, g: rollout(straight, s, g, params, jax.random.PRNGKey(0)))(s, g)
        first = jnp.where(r.reached.any(1), jnp.argmax(r.reached, axis=1) + 1, -1)
        return first, jax.vmap(episode_metrics)(r)["total_time"]

    first, total = times(starts, goals)
    assert np.all(np.asarray(first) == ref["steps"])
    assert np.allclose(np.asarray(total), ref["steps"].sum(-1))
    assert np.all(ref["axis_bound"] <= ref["steps"])
    length = np.linalg.norm(np.asarray(goals) - np.asarray(starts), axis=-1)
    assert np.allclose(ref["distance"], np.maximum(length - params.goal_radius, 0), atol=1e-6)


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (["--methods", "masac,sac"], r"unknown method 'sac'; valid: \['masac', 'orca', "),
        (["--scenes", "one_sided,corridor"], r"unknown scenario 'corridor'; valid: \['crossing'"),
        (["--fig6-scene", "random"], r"unknown scenario 'random'; valid: \['crossing'"),
        (["--backends", "bezier"], r"unknown back-end 'bezier'; valid: \['polyline'"),
    ],
)
def test_unknown_names_list_the_valid_ones(args, match, tmp_path):
    with pytest.raises(ValueError, match=match):
        ev.main(["--quick", "--out", str(tmp_path), "--no-progress", *args])
    assert not any(tmp_path.iterdir())  # failed before writing anything


def test_run_dirs_without_checkpoints(run_dir, tmp_path):
    missing = tmp_path / "nope"
    with pytest.raises(FileNotFoundError, match="no such directory"):
        ev.main(["--runs", str(missing), "--out", str(tmp_path / "o")])
    bare = tmp_path / "bare"
    bare.mkdir()
    with pytest.raises(FileNotFoundError, match="no config.json"):
        ev.main(["--runs", str(bare), "--out", str(tmp_path / "o")])
    (bare / "config.json").write_text((run_dir / "config.json").read_text())
    (bare / "checkpoints").mkdir()
    with pytest.raises(FileNotFoundError, match="has no checkpoints"):
        ev.main(["--runs", str(bare), "--out", str(tmp_path / "o")])
    with pytest.raises(FileNotFoundError, match="no policy.json"):
        ev.main(["--policy-dir", str(bare), "--out", str(tmp_path / "o"), "--methods", "masac"])
    # The command line turns these errors into a one-line message, not a traceback.
    with pytest.raises(SystemExit, match=r"^error: --runs .* has no checkpoints"):
        ev.cli(["--runs", str(bare), "--out", str(tmp_path / "o")])
    with pytest.raises(SystemExit, match=r"^error: unknown method 'sac'"):
        ev.cli(["--methods", "sac", "--out", str(tmp_path / "o")])
    assert not (tmp_path / "o").exists()


def test_notebook_is_paired_with_its_percent_script():
    jupytext = pytest.importorskip("jupytext")
    nb = jupytext.read(NOTEBOOK)
    py = jupytext.read(NOTEBOOK.with_suffix(".py"))
    assert [(c.cell_type, c.source) for c in nb.cells] == [
        (c.cell_type, c.source) for c in py.cells
    ]
    params = [c for c in nb.cells if "parameters" in c.metadata.get("tags", [])]
    assert len(params) == 1 and "alphas = [0.01, 0.05, 0.1, 0.2]" in params[0].source


def test_notebook_runs_top_to_bottom_with_a_tiny_budget(tmp_path, monkeypatch):
    nbformat = pytest.importorskip("nbformat")
    nbclient = pytest.importorskip("nbclient")
    monkeypatch.setenv("MASAC_ABLATION_BUDGET", "tiny")
    monkeypatch.setenv("MASAC_ABLATION_OUT", str(tmp_path))
    monkeypatch.setenv("JAX_PLATFORMS", "cpu")
    nb = nbformat.read(NOTEBOOK, as_version=4)
    client = nbclient.NotebookClient(
        nb, timeout=300, kernel_name="python3", resources={"metadata": {"path": str(ROOT)}}
    )
    client.execute()
    text = "".join(
        o.get("text", "") for c in nb.cells if c.cell_type == "code" for o in c.get("outputs", [])
    )
    assert "4 initial alphas x 2 seeds = 8 runs in one program" in text
    for alpha in ("0.01", "0.05", "0.1", "0.2"):
        assert f"\n| {alpha} | " in text
    from PIL import Image

    with Image.open(tmp_path / "alpha_ablation.png") as im:
        im.load()
    summary = json.loads((tmp_path / "alpha_ablation.json").read_text())
    assert summary["budget"] == "tiny"
    assert np.asarray(summary["final_success"]).shape == (4, 2)
    assert np.asarray(summary["alpha_curve_mean_over_seeds"]).shape[0] == 4
