"""experiments.evaluate (Table III, Fig. 6/7, Table V), its cases, runs, report and figures, and the
alpha-init ablation notebook."""

from __future__ import annotations

import dataclasses
import json
import re
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest
from configs import write_run
from policies import random_policy

import qp
from envs import EnvParams, scenarios
from experiments import evaluate as ev
from experiments import evaluation, report
from experiments.cases import make_case, scene_batch
from experiments.reference import straight_line_reference

ROOT = Path(__file__).resolve().parents[1]
NOTEBOOK = ROOT / "experiments" / "alpha_ablation.ipynb"
# The quick run below skips a few parts to stay fast (each costs compile time, not new code):
# ORCA with WORLD_TUNED (the same controller, other settings), the one_sided scene and two of the
# four back-ends; its corridor back-end is the paper's plain QP (--corridor paper) without the
# stretching of infeasible scenes (the world's rows and the stretching are the planner's default,
# tested in tests/test_planner.py). Its Fig. 6 scene is bilateral (12 robots, their 1.22 m arena),
# Fig. 7's crossing.
METHODS = "masac,masac_filtered,orca,maddpg,matd3,maac"
FIG6 = "bilateral"
SCENES = "crossing"
BACKENDS = "polyline,min_snap_corridor"


@pytest.fixture(scope="module")
def policy_dir(tmp_path_factory) -> Path:
    """An untrained 3-actor policy saved with Policy.save."""
    return random_policy(hidden=(16, 16)).save(tmp_path_factory.mktemp("policy") / "tiny")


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


def _initial_states(trainer, seeds: tuple[int, ...]):
    """``trainer.init`` of each PRNG seed at the config's hyper-parameters, stacked on a leading
    member axis (what a run of ``len(seeds)`` members checkpoints)."""
    keys = jnp.stack([jax.random.PRNGKey(s) for s in seeds])
    hp = jax.tree.map(lambda v: jnp.full((len(seeds),), v), trainer.config.default_hparams())
    return jax.jit(jax.vmap(trainer.init))(keys, hp)


def _tiny_run(out: Path, algorithm: str) -> Path:
    """A 2-seed run directory of ``algorithm`` with one checkpoint of its initial state and an
    ``eval.csv`` of two evaluations (the layout experiments.train writes, without the
    training)."""
    from masac_jax.algos import learner_config
    from masac_jax.config import config_to_dict
    from masac_jax.train import make_train

    config = learner_config(_tiny_config(), algorithm)
    state = _initial_states(make_train(config), (0, 1))
    write_run(out, state, {"config": config_to_dict(config), "num_seeds": 2})
    rows = ["chunk,seed,success,collision_episode,env_steps"]
    rows += [f"{c},{s},{0.1 * (c + s)},0.0,{32 * (c + 1)}" for c in (0, 1) for s in (0, 1)]
    (out / "eval.csv").write_text("\n".join(rows) + "\n")
    return out


@pytest.fixture(scope="module")
def run_dir(tmp_path_factory) -> Path:
    """A tiny MASAC run (``_tiny_run``)."""
    return _tiny_run(tmp_path_factory.mktemp("runs") / "tiny-run", "masac")


@pytest.fixture(scope="module")
def maddpg_run_dir(tmp_path_factory) -> Path:
    """A tiny MADDPG run (``_tiny_run``): the learned-baseline rows' source."""
    return _tiny_run(tmp_path_factory.mktemp("runs") / "tiny-maddpg", "maddpg")


@pytest.fixture(scope="module")
def quick(policy_dir, run_dir, maddpg_run_dir, tmp_path_factory):
    """The quick evaluation as if no baseline policy were shipped: MADDPG's row comes from its
    run, MATD3's and MAAC's stay empty."""
    import masac_jax.policy

    out = tmp_path_factory.mktemp("eval")
    with pytest.MonkeyPatch.context() as mp:
        mp.setattr(masac_jax.policy, "PRETRAINED", ("masac",))
        res = _quick_run(policy_dir, run_dir, maddpg_run_dir, out)
    return out, res


def _quick_run(policy_dir, run_dir, maddpg_run_dir, out):
    return ev.main(
        [
            "--quick",
            "--policy-dir",
            str(policy_dir),
            "--runs",
            str(run_dir),
            str(maddpg_run_dir),
            "--out",
            str(out),
            "--methods",
            METHODS,
            "--fig6-scene",
            FIG6,
            "--scenes",
            SCENES,
            "--team-sizes",
            "3",
            "--backends",
            BACKENDS,
            "--solver",
            "admm",
            "--corridor",
            "paper",
            "--retime",
            "--no-progress",
        ]
    )


def test_quick_run_writes_tables_json_and_figures(quick):
    out, res = quick
    from PIL import Image

    for name in ("fig6_bilateral.png", "fig7_generalization.png", "fig4_learning_curves.png"):
        with Image.open(out / name) as im:
            im.load()  # decodes the whole image
            assert im.size[0] > 700 and im.size[1] > 300
    data = json.loads((out / "results.json").read_text())
    assert data == res
    assert set(data) == {
        "settings",
        "methods",
        "sections",
        "cases",
        "runs",
        "learning_curves",
        "table5",
    }
    assert data["settings"]["backend_options"] == {
        "dynamics": False,
        "separation": False,
        "solver": "admm",
    }
    assert data["settings"]["retime"] == []
    assert list(data["methods"]) == METHODS.split(",")
    # MADDPG's row is the validated seed of its run (or its shipped policy); the others are empty
    assert data["methods"]["maddpg"]["implemented"]
    assert data["methods"]["maddpg"]["label"] == "MADDPG (tiny-maddpg, seed 1, chunk 1)"
    for m in ("matd3", "maac"):
        assert not data["methods"][m]["implemented"]
    sec = data["sections"]
    assert sec == {
        "table3": ["random-3-50"],
        "scenes": ["bilateral-12-60", "crossing-3-60"],
        "fig6": "bilateral-12-60",
        "fig7": ["crossing-3-60"],
        "table5": ["bilateral-12-60", "random-3-50"],
    }
    t3 = data["cases"]["random-3-50"]
    assert t3["episodes"] == ev.QUICK["episodes"] and set(t3["methods"]) == {
        "masac",
        "masac_filtered",
        "orca",
        "maddpg",
    }
    for met in t3["methods"].values():
        assert 0.0 <= met["success"] <= 1.0
        # No controller beats the dominant-axis bound of the physical reference.
        assert met["total_time"] >= t3["reference"]["axis_bound_time"] - 1e-6
    ref = t3["reference"]
    assert ref["axis_bound_time"] <= ref["total_time"] <= ref["total_time_uncapped"]
    # The 12-robot scene lives in its own arena in the scenes and in Table V alike; Table V
    # smooths the fixed scene's own (jittered) episodes.
    half = scenarios.scenario_arena("bilateral", 12)[1]
    assert data["cases"]["bilateral-12-60"]["arena_half_size"] == pytest.approx(half)
    assert "bilateral-12-100" not in data["cases"]
    assert data["table5"]["cases"]["bilateral-12-60"]["arena_half_size"] == pytest.approx(half)
    masac_run, maddpg_run = data["runs"]
    assert (masac_run["algorithm"], maddpg_run["algorithm"]) == ("masac", "maddpg")
    assert masac_run["chunk"] == 1 and maddpg_run["label"] == "MADDPG, tiny-maddpg"
    seeds = masac_run["cases"]["random-3-50"]
    assert masac_run["seeds"] == 2 and len(seeds["per_seed"]) == 2
    assert set(seeds["spread"]["success"]) == {"mean", "std", "min", "max"}
    curve = data["learning_curves"][1]
    assert curve["env_steps"] == [32.0, 64.0] and curve["per_seed"] == [[0.0, 0.1], [0.1, 0.2]]
    np.testing.assert_allclose(curve["mean"], [0.05, 0.15])
    t5 = data["table5"]["cases"]
    assert list(t5["random-3-50"]["backends"]) == BACKENDS.split(",")
    assert t5["random-3-50"]["backends"]["min_snap_corridor"]["trajectories"] == 3 * 8
    assert t5["bilateral-12-60"]["backends"]["polyline"]["trajectories"] == 12 * 2  # 2 episodes

    md = (out / "tables.md").read_text()
    assert md == report.tables_markdown(data)
    for text in (
        "| MASAC (tiny) |",
        "| MASAC (tiny) + safety filter (ORCA half-planes on local observations) |",
        "| ORCA (RVO2 defaults, perfect sensing) |",
        "| MATD3 | no trained policy shipped |",
        "| MADDPG, tiny-maddpg: mean ± std over 2 seed(s) |",
        "| MADDPG, tiny-maddpg (2 seeds) | 5.0 ± 5.0 % |",
        "| MAAC | no trained policy shipped |",
        "| Physical reference: straight line at full acceleration",
        "mean ± std over 2 seed(s)",
        "**bilateral(12), 2 episodes jittered by 0.05 m, arena half-size 1.22 m, 60-step "
        "episodes**",
        "**crossing(3), 2 episodes jittered by 0.05 m, arena half-size 1.00 m, 60-step episodes**",
        "| Original waypoints (polyline) |",
        "| Ours (minimal snap + safety zone) |",
        "0.40 m/s",
    ):
        assert text in md, text
    assert not re.search(r"\bnan\b", md, re.IGNORECASE)


def test_table5_smooths_the_rollouts_table_iii_measured(quick, policy_dir):
    """Table V's waypoints are the Table III rollouts held at the goal: smoothing them again with
    the planner gives the same numbers."""
    from masac_jax.planner import HybridPlanner, hold_at_goal
    from masac_jax.policy import Policy

    _, res = quick
    pol = Policy.load(policy_dir)
    case = make_case("random", pol.env_params(1), 3, episodes=ev.QUICK["episodes"])
    method = evaluation.Method("masac", "MASAC", pol)
    ep = evaluation.run_episodes(method, case)
    np.testing.assert_allclose(
        res["cases"][case.name]["methods"]["masac"]["total_time"],
        ep.metrics["total_time"].mean(),
    )
    wp = jax.vmap(hold_at_goal)(ep.pos, ep.reached, ep.goals)
    alone = HybridPlanner(pol, backend="polyline").smooth(wp, ep.goals)
    row = res["table5"]["cases"][case.name]["backends"]["polyline"]
    assert row["cost_energy"] == pytest.approx(float(alone.backend["cost_energy"].mean()))
    assert row["min_distance_smooth"] == pytest.approx(float(alone.min_distance_smooth.min()))
    act, speed = qp.action_profile(alone.trajectory, case.params, 0.01)
    assert row["peak_action"] == pytest.approx(float(act.max()))
    assert row["peak_speed"] == pytest.approx(float(speed.max()))
    assert row["over_action"] == pytest.approx(float(np.mean(np.asarray(act) > 1 + 1e-3)))


def test_cases_draw_scenes_in_their_own_arena():
    base = EnvParams(num_robots=1)
    case = make_case("bilateral", base, episode_length=70, episodes=3, jitter=0.02)
    assert case.name == "bilateral-12-70"
    half = scenarios.scenario_arena("bilateral", 12)[1]
    assert case.params.arena_half_size == pytest.approx(half) and case.params.num_robots == 12
    s, g = scene_batch(case)
    assert s.shape == g.shape == (3, 12, 2)
    assert np.abs(s).max() <= half and np.abs(g).max() <= half
    big = make_case("random", base, 12)
    assert (big.params.arena_half_size, big.params.episode_length) == (1.5, 100)
    assert not np.allclose(s[0], s[1])  # jittered per episode
    exact = scene_batch(make_case("bilateral", base, episodes=2))[0]
    np.testing.assert_array_equal(exact[0], exact[1])
    with pytest.raises(ValueError, match="scene set 'crossing' has 3 robots, got 5"):
        make_case("crossing", base, 5)
    with pytest.raises(ValueError, match="Case.episodes must be >= 1"):
        make_case("random", base, 3, episodes=0)
    with pytest.raises(ValueError, match="unknown scenario 'corridor'"):
        make_case("corridor", base)


def test_solver_flag_reaches_the_back_end(monkeypatch, tmp_path):
    from experiments import plan
    from masac_jax import planner

    seen = []

    class Stop(Exception):
        pass

    def record(self, *args, backend_options=None, **kwargs):
        seen.append(backend_options)
        raise Stop

    monkeypatch.setattr(planner.HybridPlanner, "__init__", record)
    with pytest.raises(Stop):
        plan.main(["--solver", "boxosqp", "--frontend", "scripted", "--out", str(tmp_path)])
    assert seen == [{"solver": "boxosqp"}]
    with pytest.raises(Stop):
        plan.main(["--corridor", "paper", "--frontend", "scripted", "--out", str(tmp_path)])
    assert seen[-1] == {"dynamics": False, "separation": False}
    captured = {}
    monkeypatch.setattr(ev, "run", lambda **kw: captured.update(kw))
    ev.main(["--solver", "boxosqp", "--out", str(tmp_path)])
    assert captured["backend_options"] == {"solver": "boxosqp"}
    ev.main(["--corridor", "paper", "--solver", "admm", "--out", str(tmp_path)])
    assert captured["backend_options"] == {"dynamics": False, "separation": False, "solver": "admm"}
    with pytest.raises(SystemExit):
        ev.main(["--solver", "cvxpy"])


def test_reference_matches_the_world():
    """The closed-form straight-line times equal a rollout of that drive in the world."""
    from masac_jax.evaluate import episode_metrics, eval_scenes, rollout

    params = EnvParams(num_robots=3, episode_length=80)
    starts, goals = eval_scenes(params, 16)
    ref = straight_line_reference(starts, goals, params)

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


def test_failure_metrics_tell_stalled_from_still_moving_robots():
    """One world, four slots, three robots: robot 0 drives to its goal, robot 1 never moves
    (stalled), robot 2 drives at 0.3 of the bound (still moving at the end); the fourth slot
    is inactive and counts nowhere."""
    from masac_jax.evaluate import (
        STALL_SPEED,
        episode_metrics,
        evaluate_case,
        failure_metrics,
        rollout,
    )

    params = EnvParams(num_robots=4, episode_length=30)
    starts = jnp.array([[-0.8, -0.8], [-0.8, 0.8], [0.8, -0.8], [0.0, 0.0]])
    goals = jnp.array([[-0.2, -0.8], [0.8, 0.8], [0.8, 0.8], [0.5, 0.5]])
    gain = jnp.array([1.0, 0.0, 0.3, 1.0])[:, None]

    def ctrl(key, obs, state):
        d = state.goal - state.pos
        return gain * d / jnp.maximum(jnp.abs(d).max(-1, keepdims=True), 1e-9)

    active = jnp.array([True, True, True, False])
    r = jax.jit(lambda: rollout(ctrl, starts, goals, params, jax.random.PRNGKey(0), None, active))()
    f = {k: float(v) for k, v in failure_metrics(r).items()}
    assert float(episode_metrics(r)["reached_fraction"]) == pytest.approx(1 / 3)
    assert f["failed"] == 2 and f["stalled"] == pytest.approx(1 / 3)
    assert f["moving"] == pytest.approx(1 / 3)
    speed = np.linalg.norm(np.asarray(r.vel[-1, 2]))
    assert speed > STALL_SPEED  # robot 2 cruises at 0.12 m/s
    left = np.linalg.norm(np.asarray(goals - r.pos[-1])[1:3], axis=-1).sum()
    assert f["distance_left"] == pytest.approx(float(left), rel=1e-5)
    with pytest.raises(ValueError, match="need per_episode=True"):
        evaluate_case(ctrl, "random3", params, 2, metrics=failure_metrics)


def test_table5_only_rewrites_table5_and_keeps_the_rest(quick, policy_dir, tmp_path):
    """``--table5-only`` measures Table V again into an existing results directory: the new
    back-ends replace Table V, every other entry stays, the file records both commands, and a
    different MASAC front-end is refused before any work."""
    import shutil

    src, before = quick
    out = tmp_path / "eval"
    shutil.copytree(src, out)
    common = ["--quick", "--out", str(out), "--fig6-scene", FIG6, "--team-sizes", "3"]
    common += ["--methods", "masac", "--no-progress"]
    res = ev.main([*common, "--policy-dir", str(policy_dir), "--table5-only",
                   "--backends", "polyline"])  # fmt: skip
    assert [list(c["backends"]) for c in res["table5"]["cases"].values()] == [["polyline"]] * 2
    assert [list(c["backends"]) for c in before["table5"]["cases"].values()] != [["polyline"]] * 2
    for key in ("cases", "runs", "methods", "sections", "learning_curves"):
        assert res[key] == before[key], key
    assert res["settings"]["command"] == before["settings"]["command"]
    assert "--table5-only" in res["settings"]["table5_command"]
    assert json.loads((out / "results.json").read_text())["table5"] == res["table5"]
    assert "Table V measured again on its own" in (out / "tables.md").read_text()
    other = random_policy(hidden=(8,)).save(tmp_path / "other")
    with pytest.raises(ValueError, match="was written with the MASAC front-end"):
        ev.main([*common, "--policy-dir", str(other), "--table5-only"])
    with pytest.raises(FileNotFoundError, match="no results.json"):
        ev.main([*common[:1], "--out", str(tmp_path / "empty"), "--table5-only", "--no-progress"])


@pytest.mark.parametrize(
    ("args", "match"),
    [
        (
            ["--methods", "masac,sac"],
            r"unknown method 'sac'; valid: \['masac', 'masac_filtered', 'orca', ",
        ),
        (["--scenes", "one_sided,corridor"], r"unknown scenario 'corridor'; valid: \['crossing'"),
        (["--fig6-scene", "random"], r"unknown scenario 'random'; valid: \['crossing'"),
        (["--backends", "bezier"], r"unknown back-end 'bezier'; valid: \['polyline'"),
        (["--table5-frontend", "sac"], r"--table5-frontend 'sac' must be one of the evaluated"),
        (["--team-sizes", "3,0"], r"team size must be an int >= 1, got 0"),
        (["--team-sizes", "3,x"], r"--team-sizes must be comma-separated ints"),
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
    assert len(params) == 1 and 'run_dir = os.environ.get("MASAC_ABLATION_RUN"' in params[0].source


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
    assert "2 initial alphas x 2 seeds in one program" in text
    for alpha in ("0.01", "0.2"):
        assert f"\n| {alpha} | " in text
    from PIL import Image

    with Image.open(tmp_path / "run" / "alpha_ablation.png") as im:
        im.load()
    summary = json.loads((tmp_path / "run" / "alpha_ablation.json").read_text())
    assert summary["budget"] == "tiny" and summary["alphas"] == [0.01, 0.2]
    assert np.asarray(summary["final_validation_success"]).shape == (2, 2)
    assert np.asarray(summary["final_alpha"]).shape == (2, 2)
    # every member evaluated on test scenes at the checkpoint chosen on validation
    assert "| alpha_init | test success, 3 robots | test success, 6 robots |" in text
    assert set(summary["test"]) == {"0.01", "0.2"} and summary["test_episodes"] == 8
    per_case = summary["test"]["0.2"]
    assert sorted(per_case) == ["random-3-50", "random-6-100"]
    assert all(len(v["success"]) == 2 for v in per_case.values())


def test_plan_speed_table_renders_ratios_and_the_command():
    """bench_plan's speed results: ratios to RVO2 and to the smallest batch, per row."""
    sp = {
        "scenes": 8,
        "reps": 2,
        "rvo2_ms": 0.5,
        "batches": [
            {"batch": 1, "planner_ms": 40.0, "frontend_ms": 2.0, "stretched": 1},
            {"batch": 8, "planner_ms": 30.0, "frontend_ms": 1.0, "stretched": 1},
        ],
    }
    md = report.plan_speed_md(sp)
    assert "| 1 | 40.00 | 2.00 | 0.500 | 80.0 | 1.00 | 1 |" in md
    assert "| 8 | 30.00 | 1.00 | 0.500 | 60.0 | 0.75 | 1 |" in md
    doc = dict(command="python -m experiments.bench_plan", seconds=3, device="cpu", jax="0")
    doc.update(machine="x86_64, 2 cores", solver="auto", seed=1, speed=sp)
    assert md in report.plan_speed_md(doc) and "median of 2 passes" in report.plan_speed_md(doc)
    for b, ms in zip(sp["batches"], (120.0, 60.0), strict=True):  # bench_plan --dense
        b["dense_ms"] = ms
    md = report.plan_speed_md(sp)
    assert "dense Newton system (ms/scene) | dense / planner |" in md
    assert "| 1 | 40.00 | 2.00 | 0.500 | 80.0 | 1.00 | 1 | 120.00 | 3.00 |" in md
    assert "| 8 | 30.00 | 1.00 | 0.500 | 60.0 | 0.75 | 1 | 60.00 | 2.00 |" in md


def test_plan_breakdown_table_gives_each_programs_share_and_the_calls_remainder():
    """bench_plan --breakdown's table: per-scene time and share of each program, the remainder of
    the whole call, and the iteration line."""
    bd = {
        "scenes": 8,
        "reps": 2,
        "plan_ms_per_scene": 10.0,
        "stages": [
            {"stage": "front-end rollouts", "scenes": 8, "batch": 8, "ms_per_scene": 1.0},
            {"stage": "back-end", "scenes": 8, "batch": 8, "ms_per_scene": 6.0},
            {"stage": "retry", "scenes": 3, "batch": 3, "ms_per_scene": 2.0, "feasible": 2},
        ],
        "iterations": {
            "mean": 11.5,
            "median": 11.0,
            "p90": 15.0,
            "max": 30,
            "group": 64,
            "group_slowest_mean": 30.0,
        },
    }
    md = report.plan_breakdown_md({"speed": {"breakdown": bd}})
    assert "| front-end rollouts | 8 | 8 | 1.00 | 10 % |" in md
    assert "| retry (2 feasible) | 3 | 3 | 2.00 | 20 % |" in md
    assert "dispatch; and the timing's spread) | | | 1.00 | 10 % |" in md
    assert "| the whole call | 8 | 8 | 10.00 | 100 % |" in md
    assert "mean 11.5, median 11, 90th percentile 15, max 30" in md and "64 trajectories" in md


def test_plan_speed_refuses_batches_that_do_not_divide_the_scenes():
    from experiments import bench_plan

    with pytest.raises(ValueError, match=r"--batches must divide the scene count 4"):
        bench_plan.speed([1, 3], 1, None, pool=4)


def test_bench_plan_snap_cost_uses_each_trajectorys_own_durations():
    """A batch mixing stretched and unstretched scenes: each trajectory's snap cost is the one it
    has alone, and the same normalized polynomial stretched by 1.1 costs 1.1**-7 as much."""
    from experiments.bench_plan import _snap

    coeffs = np.random.default_rng(0).normal(size=(1, 4, 6, 2))  # order 5, 4 segments
    coeffs = np.concatenate([coeffs, coeffs])
    durations = np.array([[0.1] * 4, [0.11] * 4])
    both = _snap(qp.Trajectory(coeffs=coeffs, durations=durations, status=None))
    alone = [_snap(qp.Trajectory(coeffs=coeffs[i:i + 1], durations=durations[i:i + 1],
                                 status=None))[0] for i in range(2)]  # fmt: skip
    np.testing.assert_allclose(both, alone, rtol=1e-12)
    np.testing.assert_allclose(both[1] / both[0], 1.1**-7, rtol=1e-9)
    assert both[0] > 0


def test_compare_validation_scores_every_seed_and_their_mean(run_dir, tmp_path):
    from experiments import compare_validation

    out = tmp_path / "v.json"
    args = [str(run_dir), "--out", str(out), "--cases", "random3=3", "crossing=2", "--failures"]
    doc = compare_validation.main(args)
    assert json.loads(out.read_text()) == doc
    assert doc["command"] == "python -m experiments.compare_validation " + " ".join(args)
    seeds = [v for k, v in doc["policies"].items() if k.startswith(f"{run_dir} seed")]
    assert len(seeds) == 2 and all(set(r) == {"random3", "crossing"} for r in seeds)
    assert all(0.0 <= x <= 1.0 for r in seeds for pair in r.values() for x in pair)
    (mean,) = doc["means"].values()
    for case in ("random3", "crossing"):
        want = [round(float(np.mean([r[case][i] for r in seeds])), 3) for i in (0, 1)]
        assert mean[case] == want
    # the documents' validation tables render this file: one row per run, its means per case
    from experiments.report import SOURCES, TABLES, failures_md, validation_md

    table = validation_md(doc).splitlines()
    assert table[0] == "| run | random3 | crossing |"
    s, c = mean["random3"]
    assert table[2].startswith(f"| `{run_dir}`, mean over 2 seeds | {s:.3f} / {100 * c:.1f} % |")
    assert table[-1] == f"`{doc['command']}`"
    assert {"val_s12x3", "val_k6x3"} <= set(SOURCES) and TABLES["val_k6x3"][1] is validation_md
    # --failures: per seed and case, and their means, rendered as the failures tables
    (fmean,) = doc["failure_means"].values()
    assert set(doc["failures"]) == {k for k in doc["policies"] if k.startswith(f"{run_dir} seed")}
    for case in ("random3", "crossing"):
        f = fmean[case]
        assert 0.0 <= f["stalled"] + f["moving"] <= 1.0 - s * (case == "random3") + 1e-3
        assert f["distance_left"] >= 0.0
    st, mv, left = (fmean["random3"][k] for k in ("stalled", "moving", "distance_left"))
    row = failures_md(doc).splitlines()[2]
    assert row.startswith(f"| `{run_dir}`, mean over 2 seeds | {100 * st:.1f} % / {100 * mv:.1f} %")
    assert TABLES["failures_k6x3"][1] is failures_md
    assert "without `--failures`" in failures_md(json.loads(Path(SOURCES["val_k6x3"]).read_text()))
    with pytest.raises(ValueError, match="--cases takes NAME=EPISODES"):
        compare_validation.parse_cases(["random5=3"])
    with pytest.raises(ValueError, match="--cases takes NAME=EPISODES"):
        compare_validation.parse_cases(["random3=0"])
    with pytest.raises(ValueError, match=r"run_dirs: .* \(no config.json\)"):
        compare_validation.main([str(tmp_path), "--out", str(out)])


def test_compare_validation_averages_each_seeds_weights_over_the_last_checkpoints(
    run_dir, tmp_path, monkeypatch
):
    """``--average-last 2``: each seed is scored at the mean of its actor parameters at the
    chosen checkpoint and the kept one before it (``average_policies``), and says so."""
    import shutil

    from experiments import compare_validation
    from masac_jax.config import config_from_dict
    from masac_jax.policy import load_policies
    from masac_jax.train import make_train

    run = tmp_path / "run"
    shutil.copytree(run_dir, run)
    meta = json.loads((run / "config.json").read_text())
    state = _initial_states(make_train(config_from_dict(meta["config"])), (7, 8))
    write_run(run, state, meta, step=2, score=0.2)  # eval.csv's chunk 1 scores higher: chosen
    scored = []
    metrics = compare_validation.case_metrics
    monkeypatch.setattr(
        compare_validation,
        "case_metrics",
        lambda pol, *a, **k: scored.append(pol) or metrics(pol, *a, **k),
    )
    out = tmp_path / "v.json"
    doc = compare_validation.main([str(run), "--out", str(out), "--cases", "random3=3",
                                   "--average-last", "2"])  # fmt: skip
    assert "averaged over the 2 newest kept checkpoints" in doc["what"]
    assert len(scored) == 2
    both = zip(load_policies(run, 1), load_policies(run, 2), strict=True)
    for seed, (one, two) in enumerate(both):
        assert f"{run} seed {seed}, checkpoints chunks 1, 2 averaged" in doc["policies"]
        leaves = [jax.tree.leaves(p.actor_params) for p in (one, two, scored[seed])]
        for x, y, m in zip(*leaves, strict=True):
            np.testing.assert_allclose(m, (np.asarray(x) + np.asarray(y)) / 2, rtol=1e-6)
        assert not all(np.allclose(x, y) for x, y in zip(*leaves[:2], strict=True))
    assert compare_validation.averaged_steps(run, 2, 5) == [1, 2]
    assert compare_validation.averaged_steps(run, 1, 2) == [1]
    with pytest.raises(ValueError, match="--average-last must be an int >= 1, got 0"):
        compare_validation.main([str(run), "--out", str(out), "--average-last", "0"])


def test_case_metrics_compiles_once_for_every_seed_and_scores_each_seeds_own_params():
    from experiments import export_policy as ep
    from masac_jax.evaluate import CASES, evaluate_case

    pols = [random_policy(seed=s, hidden=(8,)) for s in (0, 1)]
    before = len(ep._PROGRAMS)
    got = [ep.case_metrics(p, "random3", 4, "val") for p in pols]
    assert len(ep._PROGRAMS) == before + 1
    (program,) = list(ep._PROGRAMS.values())[before:]
    assert program._cache_size() == 1
    base = pols[1].env_params(CASES["random3"].num_robots)
    direct = jax.jit(lambda: evaluate_case(pols[1].controller, "random3", base, 4, "val"))()
    assert got[1] == {k: float(v) for k, v in direct.items()}
    assert got[0]["total_reward"] != got[1]["total_reward"]
    with_failures = ep.case_metrics(pols[1], "random3", 4, "val", failures=True)
    assert {k: with_failures[k] for k in got[1]} == got[1]
    assert {"stalled", "moving", "distance_left"} <= set(with_failures)


def test_training_curves_table_averages_seeds_and_cases_from_eval_csv(tmp_path):
    from experiments.report import SHIPPED_CURVES, TABLES, _load_sources, training_curves_md

    header = "chunk,seed,env_steps,random3/success,random3/collision_episode,"
    header += "random6/success,random6/collision_episode"
    rows = ["1,0,100,0.5,0.0,0.7,0.2", "1,1,100,0.7,0.1,0.9,0.1", "2,0,200,1.0,0.0,1.0,0.0"]
    (tmp_path / "a_eval.csv").write_text("\n".join([header, *rows]) + "\n")
    (tmp_path / "a_val.json").write_text("{}")  # other files in the folder are not curves
    runs = _load_sources({"training_curves": tmp_path})["training_curves"]
    assert set(runs) == {"a"} and len(runs["a"]) == 3
    table = training_curves_md(runs, rows=(("a", "run a"),), steps=(100, 200, 300)).splitlines()
    assert table[0] == "| world-steps | 0k | 0k | 0k |"
    # 100 steps: success (0.5 + 0.7 + 0.7 + 0.9) / 4, collisions (0 + 0.2 + 0.1 + 0.1) / 4
    assert table[2] == "| run a | 0.70 / 0.10 | 1.00 / 0.00 | - |"
    assert table[-1] == "From `a_eval.csv` in `docs/results/training/`."
    # the committed table's runs all have their eval.csv committed
    committed = _load_sources({"training_curves": report.SOURCES["training_curves"]})
    assert {name for name, _ in SHIPPED_CURVES} <= set(committed["training_curves"])
    assert TABLES["training_curves"] == ("training_curves", training_curves_md)


def test_alone_drives_each_robot_of_a_scene_as_a_team_of_one():
    """experiments.alone: a team of one is alone, so both columns agree; with two robots, each
    robot's steps alone are those of a one-robot rollout from its own start to its own goal."""
    from experiments.alone import alone_case
    from masac_jax.baselines.scripted import ScriptedPolicy
    from masac_jax.evaluate import rollout
    from masac_jax.frontends import as_controller

    base = EnvParams(num_robots=1)
    one = alone_case(ScriptedPolicy(base), make_case("random", base, 1, episodes=4))
    assert one["team_success"] == one["alone_success"] > 0
    assert one["team_failed_alone_too"] == one["team_failed"]
    case = make_case("random", base, 2, episodes=3)
    two = alone_case(ScriptedPolicy(base), case, detail=True)
    starts, goals = scene_batch(case)
    p1 = case.params.replace(num_robots=1)
    r = rollout(
        as_controller(ScriptedPolicy(base), p1),
        starts[2, 1:],
        goals[2, 1:],
        p1,
        jax.random.PRNGKey(0),
    )
    reached = np.asarray(r.reached)[:, 0]
    steps = int(reached.argmax()) + 1 if reached.any() else p1.episode_length + 1
    assert two["alone_steps"][2][1] == steps
    assert 0 <= two["team_failed_alone_too"] <= two["team_failed"] <= 3
    bins = [b for b in two["by_slack"] if b["scenes"]]
    assert sum(b["scenes"] for b in two["by_slack"]) == 3
    for key in ("team_success", "alone_success"):
        assert sum(b["scenes"] * b[key] for b in bins) == pytest.approx(3 * two[key])
    slack = report.alone_slack_md({"cases": [two]})
    assert "| 2 robots, 3 scenes |" in slack and "under 80 % of the episode" in slack
    md = report.alone_md({"cases": [two]})
    assert (
        f"| 2 robots, arena half-size {two['arena_half_size']:.2f} m, "
        f"{two['episode_length']} steps | 3 |" in md
    )
