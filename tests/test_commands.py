"""The documented commands: ``make demo``'s command and its files, the README's commands and code
(run as written where short), every documented experiments command parses, the generated tables
match their results files, and the package imports lazily."""

from __future__ import annotations

import json
import re
import shlex
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

from experiments import report

ROOT = Path(__file__).resolve().parents[1]
README = ROOT / "README.md"
DOCS = sorted((ROOT / "docs").glob("*.md"))
LONG = {
    "make test": "the whole test suite (this file is part of it)",
    "make demo": "creates .venv and installs the project; its command is run below",
    "python -m experiments.report --readme": "rewrites the documents; --check is run below",
    "python -m experiments.bench_plan --targets --figure docs/results/backend/separation.png "
    "--out docs/results/backend/targets.json": (
        "the back-end's targets on 3 x 64 scenes (about 20 min); its parts are tested in "
        "test_planner.py and test_qp_world.py"
    ),
    "python -m experiments.bench_env --quick": (
        "a benchmark (minutes, against JaxMARL from the bench extra); its world is tested in "
        "test_env.py"
    ),
    "python -m experiments.bench_plan --batches 1 64 256 --reps 3 --dense --breakdown "
    "--out docs/results/backend/speed.json": (
        "a benchmark (about 10 min) that rewrites a committed results file; the planner and the "
        "breakdown are tested in test_planner.py, the tables' renderers in test_experiments.py"
    ),
    "python -m experiments.alone --out docs/results/evaluate/alone.json": (
        "rewrites a committed results file (about 30 s of rollouts after the compiles); run small "
        "in test_alone_drives_each_robot_of_a_scene_as_a_team_of_one"
    ),
    "python -m experiments.bench_qp --batches 1 64 256 --solvers auto dense --segments 50 100 "
    "200": (
        "a benchmark (about 7 min, C OSQP on 3 + 48 + 48 trajectories); the script is run small "
        "in test_bench_qp_runs_small"
    ),
    "python -m experiments.evaluate --table5-only --out docs/results/evaluate": (
        "rewrites Table V of a committed results file (about 2 min); run small in "
        "test_table5_only_rewrites_table5_and_keeps_the_rest"
    ),
    "python -m experiments.evaluate --runs runs/aavgf2long --out docs/results/evaluate": (
        "regenerates the committed results from the shipped MASAC's training run (7 to 9 "
        "min); the quick evaluation is tested in test_experiments.py"
    ),
}
"""README commands not run as written here, and why."""


def _env() -> dict[str, str]:
    import os

    return {**os.environ, "JAX_PLATFORMS": "cpu", "PYTHONPATH": str(ROOT)}


def _run(args: list[str], timeout: float = 600) -> subprocess.CompletedProcess:
    return subprocess.run(
        args, cwd=ROOT, env=_env(), capture_output=True, text=True, timeout=timeout
    )


def _blocks(text: str, lang: str) -> list[str]:
    return re.findall(rf"```{lang}\n(.*?)```", text, re.S)


def _commands(text: str) -> list[str]:
    """Shell commands of a document: the lines of its bash blocks (comments dropped) and the
    inline ``python -m ...`` and ``make ...`` spans."""
    out = []
    for block in _blocks(text, "bash"):
        out += [line.split("  #")[0].strip() for line in block.splitlines() if line.strip()]
    out += re.findall(r"`((?:python -m|make) [^`]+)`", text)
    return list(dict.fromkeys(out))


def _demo_command() -> list[str]:
    recipe = re.search(r"^demo:.*\n\t(.+)$", (ROOT / "Makefile").read_text(), re.M)[1]
    assert recipe.startswith("$(PY) ")
    return shlex.split(recipe.removeprefix("$(PY) "))


def test_make_demo_command_writes_its_files(tmp_path):
    from PIL import Image

    from masac_jax.planner import PlanResult
    from qp import Reason

    cmd = _demo_command()
    assert cmd == ["-m", "experiments.plan", "--scenario", "crossing", "--out", "out/demo"]
    out = tmp_path / "demo"
    got = _run([sys.executable, *cmd[:-1], str(out)])
    assert got.returncode == 0, got.stderr[-3000:]
    assert "crossing: MASAC (shipped policy) + min_snap_corridor" in got.stdout
    for name in ("trajectories.png", "profile.png"):
        with Image.open(out / name) as im:
            im.load()
            assert im.format == "PNG" and im.size[0] > 500 and im.size[1] > 500
    with Image.open(out / "animation.gif") as im:
        assert im.format == "GIF" and im.n_frames == 60
    res = PlanResult.load(out / "plan.json")
    assert res.waypoints.shape == (3, 51, 2) and res.trajectory.method == "min_snap_corridor"
    assert bool(res.reached.all()) and float(res.frontend["success"]) == 1.0
    np.testing.assert_array_equal(res.arrival_step.sum(), res.frontend["total_time"])
    # every robot's plan drivable and apart; a robot the float32 interior point leaves short of
    # its gap tolerance (the demo's robot 0: 1.5e-3 against 1e-3 at every iteration cap tried)
    # keeps its best feasible point, flagged
    st = res.status
    assert bool(st.feasible.all()) and bool(st.safe.all()) and not bool(st.infeasible.any())
    assert np.all(st.converged | (st.fallback & (np.asarray(st.reason) == Reason.MAX_ITER)))
    meta = json.loads((out / "plan.json").read_text())["metadata"]
    assert meta["scenario"] == "crossing" and meta["frontend"] == "MASAC (shipped policy)"
    assert f"{float(res.min_distance_smooth):.3f} m" in got.stdout


def test_readme_starts_with_the_two_commands():
    text = README.read_text()
    head = text.split("```bash\n", 1)
    assert head[0].strip() == "# masac-jax"
    first = head[1].split("```", 1)[0].splitlines()
    assert [line.split("#")[0].strip() for line in first] == ["make demo", "make test"]


def test_readme_commands_run_as_written():
    """Each README command is run here as written, or listed in LONG with the reason."""
    text = README.read_text()
    commands = _commands(text)
    runs = {"python -m experiments.plan --scenario crossing --out out/demo": "make demo's"}
    short = [c for c in commands if c not in LONG and c not in runs]
    for command in short:
        got = _run(shlex.split(command.replace("python", sys.executable, 1)), timeout=300)
        assert got.returncode == 0, (command, got.stderr[-2000:])
    assert _run([sys.executable, "-m", "experiments.report", "--check"]).returncode == 0
    assert set(commands) <= set(LONG) | set(runs) | set(short)


def test_bench_qp_runs_small():
    """The QP benchmark on two scenes, C OSQP on one of them (``--c-max 3``, which ``--quick``
    keeps) with its iteration cap lowered (the scene has trajectories with no feasible point,
    which run to the cap), and a 20-segment sweep: both tables and the ratio lines."""
    args = ["--quick", "--batches", "2", "--solvers", "auto", "dense", "--c-max", "3"]
    args += ["--c-iters", "3000"]
    args += ["--segments", "20"]
    got = _run([sys.executable, "-m", "experiments.bench_qp", *args], timeout=300)
    assert got.returncode == 0, got.stderr[-2000:]
    assert re.search(r"^\| 2 \| interior point \(auto: banded", got.stdout, re.M), got.stdout
    assert "| 2 | interior point, dense float32 Newton system |" in got.stdout
    assert "scenes 2: the banded Newton system is" in got.stdout
    assert "| 2 | C osqp eps 1e-3 (3 traj.) |" in got.stdout
    assert "C OSQP: at most 3000 iterations" in got.stdout
    assert "scenes 2: the interior point is" in got.stdout
    assert "ADMM" not in got.stdout and "BoxOSQP" not in got.stdout  # --solvers auto
    assert re.search(r"^\| 20 \| 38 / 138 \|", got.stdout, re.M), got.stdout


def test_bench_env_selection_runs_small(capsys):
    """``bench_env --selection``: both k-nearest selections timed per team size, its table
    printed, and the world's switch left as it was."""
    from envs import world
    from experiments import bench_env

    saved = world.EXCHANGE_MAX_OTHERS
    args = ["--selection", "4", "--sizes", "3", "--steps", "3", "--reps", "1"]
    rows = bench_env.main([*args, "--min-time", "0"])["selection"]
    assert [(r["robots"], r["worlds"]) for r in rows] == [(4, 3)]
    assert all(r["top_k"] > 0 and r["exchange"] > 0 for r in rows)
    assert world.EXCHANGE_MAX_OTHERS == saved
    assert re.search(r"^\| 4 \| 3 \| .* \| [0-9.]+x \|$", capsys.readouterr().out, re.M)


def test_readme_python_code_runs_as_written():
    (code,) = _blocks(README.read_text(), "python")
    got = _run([sys.executable, "-c", code], timeout=600)
    assert got.returncode == 0, got.stderr[-3000:]


def _documented_experiment_commands() -> list[tuple[str, list[str]]]:
    out = []
    for doc in (README, *DOCS):
        for command in _commands(doc.read_text()):
            words = shlex.split(command)
            if words[:2] == ["python", "-m"] and words[2].startswith("experiments."):
                out.append((f"{doc.name}: {command}", words[2:]))
    return out


@pytest.mark.parametrize(
    ("where", "words"), _documented_experiment_commands(), ids=lambda x: str(x)[:60]
)
def test_documented_experiment_commands_parse(where, words):
    """Every ``python -m experiments.X ...`` of the README and docs names a module that exists
    and, for the command-line tools other than the benchmarks, flags they accept."""
    import importlib
    import importlib.util

    assert importlib.util.find_spec(words[0]) is not None, where
    if words[0].startswith("experiments.bench_"):
        return
    module = importlib.import_module(words[0])
    args = words[1:]
    if words[0] == "experiments.train":  # --resume would look for the run directory
        module.parse([a for a in args if a != "--resume"])
    else:
        module._parser().parse_args(args)


def test_generated_tables_match_their_results_files():
    assert report.stale_tables() == []


def test_a_stale_or_unmarked_table_is_detected(tmp_path):
    doc = tmp_path / "README.md"
    text = README.read_text()
    assert "| MASAC (shipped policy) | 3." in text
    doc.write_text(
        text.replace("| MASAC (shipped policy) | 3.", "| MASAC (shipped policy) | 4.", 1)
    )
    assert report.stale_tables((doc,)) == [f"{doc}: table3"]
    doc.write_text("<!-- table:table9 -->\n<!-- /table:table9 -->\n")
    with pytest.raises(ValueError, match=r"unknown tables \['table9'\]"):
        report.stale_tables((doc,))
    doc.write_text("<!-- table:table3 -->\n")
    with pytest.raises(ValueError, match="unbalanced table markers"):
        report.stale_tables((doc,))


def test_every_readme_table_is_generated():
    """A README line that belongs to a markdown table stands between table markers."""
    inside = False
    for line in README.read_text().splitlines():
        if re.match(r"<!-- table:\w+ -->", line):
            inside = True
        elif re.match(r"<!-- /table:\w+ -->", line):
            inside = False
        elif line.startswith("|"):
            assert inside, line


@pytest.mark.parametrize(
    "code",
    [
        "import masac_jax.config",
        "import experiments.train\ntry:\n    experiments.train.cli(['--help'])\n"
        "except SystemExit:\n    pass",
    ],
    ids=["import masac_jax.config", "experiments.train --help"],
)
def test_config_and_train_help_load_neither_planner_nor_qp(code):
    probe = (
        f"{code}\nimport sys\nprint(sorted(m for m in sys.modules if m.split('.')[0] in "
        "('qp', 'jaxopt') or m in ('masac_jax.planner', 'masac_jax.frontends')))"
    )
    got = _run([sys.executable, "-c", probe], timeout=120)
    assert got.returncode == 0, got.stderr[-2000:]
    assert got.stdout.strip().splitlines()[-1] == "[]"


def test_lazy_package_exports_resolve():
    import masac_jax

    assert masac_jax.HybridPlanner.__name__ == "HybridPlanner"
    assert set(masac_jax.__all__) <= set(dir(masac_jax))
    with pytest.raises(AttributeError, match="has no attribute 'nope'"):
        masac_jax.nope  # noqa: B018


def test_backend_figure_sentence_matches_targets_json():
    """docs/backend.md's closest approaches of the separation figure's scene are the ``figure``
    entry that ``bench_plan --targets --figure`` wrote into targets.json (to the printed mm)."""
    fig = json.loads((ROOT / "docs/results/backend/targets.json").read_text())["sizes"][0]
    fig = fig["figure"]
    text = (ROOT / "docs/backend.md").read_text()
    m = re.search(
        r"the waypoints keep (\d\.\d{3}) m; the paper's\s+QP passes at (\d\.\d{3}) m; with the "
        r"world's and the separation rows the closest approach is (\d\.\d{3}) m",
        text,
    )
    assert m, "the figure sentence of docs/backend.md is missing"
    want = [fig[k] for k in ("waypoints_min_distance", "paper_min_distance", "ours_min_distance")]
    assert [float(g) for g in m.groups()] == [round(w, 3) for w in want]
    assert fig["paper_min_distance"] < 0.3 <= fig["ours_min_distance"]
