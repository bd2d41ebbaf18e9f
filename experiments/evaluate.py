"""Section IV of the paper: Table III, Fig. 6, the larger fixed scenes (Fig. 7) and Table V.

    python -m experiments.evaluate                       # the shipped policy, full run (~2 min)
    python -m experiments.evaluate --runs runs/NAME ...  # plus every seed of each training run
    python -m experiments.evaluate --policy-dir DIR      # a Policy.save() directory as MASAC
    python -m experiments.evaluate --quick               # a few episodes (smoke test)
    python -m experiments.evaluate --table5-only --out DIR   # re-measure Table V in DIR's results
    python -m experiments.evaluate --out docs/results/evaluate   # the committed results

Writes into ``--out`` (default ``out/eval``):

- ``results.json``: every number of the tables (per seed for ``--runs``) and the settings;
  ``python -m experiments.report`` renders it, and the README's tables come from the committed
  one;
- ``tables.md``: Table III on ``--episodes`` random scenes per team size of ``--team-sizes``
  (from the fixed evaluation key ``masac_jax.evaluate.EVAL_SEED``, disjoint from every training
  key) for every method of ``--methods`` (empty rows for the paper's learned baselines without a
  policy here), the spread over the seeds of each run of ``--runs`` and the physical reference;
  the fixed
  scenes (Fig. 6 and ``--scenes``); a large team (``--large`` robots, MASAC in one batched call,
  with its wall time); Table V (the back-ends on the waypoints of ``--table5-frontend``'s rollouts
  of the Fig. 6 scene and of Table III's first team size);
- ``fig6_SCENE.png``: the Fig. 6 scene for each method side by side, with a bar chart of the
  minimum pairwise distances;
- ``fig7_generalization.png``: the larger scenes for each method, with bar charts of total
  distance and average time;
- ``fig4_learning_curves.png`` (with ``--runs``): validation success against world-steps for each
  run, mean and spread over its seeds (the paper's Fig. 4).

``--table5-only`` re-measures Table V alone (after a change of the back-end) and rewrites it into
the ``results.json`` and ``tables.md`` already in ``--out``, leaving every other number as it was;
the file then records the command of each part (``settings.command``, ``settings.table5_command``)
and the MASAC front-end must be the one that wrote the file.

A learned baseline (``maddpg``, ``matd3``, ``maac``) is its shipped policy
(``load_pretrained(name)``) where there is one, else the validation-chosen seed and checkpoint of
the run of ``--runs`` that learner trained, else an empty row.

Every method runs in the same world with the same scenes and the same reward, through one rollout
per method and case (``experiments.evaluation``). ORCA reads the full state (perfect sensing); the
learned and scripted policies read each robot's own observation.
"""

from __future__ import annotations

import json
import math
import sys
import time
from pathlib import Path
from typing import Any

from experiments._cli import (
    add_solver,
    command,
    parser,
    retime_option,
    solver_options,
    split_names,
    validate_names,
    write_json,
)
from experiments.cases import FIXED_SCENES, make_case
from experiments.paper import LEARNED_BASELINES

__all__ = ["DEFAULT_METHODS", "METHODS", "QUICK", "cli", "main", "run"]

METHODS = ("masac", "masac_filtered", "orca", "orca_tuned", "scripted") + LEARNED_BASELINES
"""Methods ``--methods`` accepts; a learned baseline with neither a shipped policy nor a run of
``--runs`` gives an empty row."""
DEFAULT_METHODS = ("masac", "masac_filtered", "orca", "orca_tuned") + LEARNED_BASELINES
DEFAULT_SCENES = ("one_sided", "bilateral")
DEFAULT_TEAM_SIZES = (3, 6, 12, 24)
"""Table III's team sizes: random scenes in the 2 m arena for 3 and 6 robots, the 3 m arena for
12, the same density for 24 (``masac_jax.evaluate.random_case``)."""
QUICK = {"episodes": 8, "scene_steps": 60, "scene_episodes": 2, "large": 0, "large_episodes": 2}
"""``--quick``: the settings of a small fast run (the test suite's)."""


def _write_results(out: Path, res: dict[str, Any]) -> None:
    """``res`` as ``out/results.json`` and its tables as ``out/tables.md``."""
    from experiments import report

    (out / "tables.md").write_text(report.tables_markdown(res))
    write_json(out / "results.json", res)


def _masac_frontend(policy_dir: Path | None, runs: tuple[Path, ...]) -> tuple[Any, str]:
    """The MASAC front-end and its label: ``--policy-dir``, else the shipped policy, else the
    best seed of the first MASAC run of ``--runs``."""
    from experiments.evaluation import run_algorithm
    from masac_jax.frontends import load_frontend
    from masac_jax.policy import PRETRAINED_DIR

    if policy_dir is not None:
        if not (Path(policy_dir) / "policy.json").exists():
            raise FileNotFoundError(
                f"--policy-dir {policy_dir}: no policy.json (a directory written by Policy.save)"
            )
        return load_frontend(policy_dir)
    if (PRETRAINED_DIR / "policy.json").exists():
        return load_frontend("pretrained")
    masac_runs = [r for r in runs if run_algorithm(r) == "masac"]
    if masac_runs:
        return load_frontend(masac_runs[0])
    raise FileNotFoundError(
        f"no shipped policy in {PRETRAINED_DIR} (policy.json); pass --policy-dir DIR (a "
        f"Policy.save directory) or --runs RUN_DIR, or leave masac out of --methods"
    )


def _update_table5(
    out: Path, masac, t5_method, table5, backends, backend_options, retime, command, say
) -> dict[str, Any]:
    """``--table5-only``: Table V measured again and written into ``out``'s results."""
    import jax

    from experiments import evaluation

    t0 = time.perf_counter()
    res = json.loads((out / "results.json").read_text())
    s = res["settings"]
    info = _jsonable(masac[0].info) if masac else None
    if s.get("masac") != (masac[1] if masac else None) or s.get("policy_info") != info:
        raise ValueError(
            f"--table5-only: {out / 'results.json'} was written with the MASAC front-end "
            f"{s.get('policy_info')}, not {info}; run the whole evaluation instead"
        )
    say(f"Table V: {list(backends)} on {t5_method.name}'s waypoints")
    _, rollouts = evaluation.evaluate_methods([t5_method], table5, {})
    res["table5"] = _jsonable(
        {
            "frontend": t5_method.name,
            "label": t5_method.label,
            "cases": evaluation.smooth_with_backends(
                t5_method, table5, rollouts, backends, backend_options, retime
            ),
        }
    )
    s["table5_command"] = command
    s["table5_backend_options"] = dict(backend_options or {})
    s["table5_jax"] = jax.__version__
    s["table5_runtime_s"] = time.perf_counter() - t0
    _write_results(out, res)
    say(f"wrote Table V into {out / 'results.json'} and tables.md")
    return res


def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items()}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if hasattr(x, "tolist"):
        return _jsonable(x.tolist())
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def run(
    out: Path = Path("out/eval"),
    runs: tuple[Path, ...] = (),
    policy_dir: Path | None = None,
    episodes: int = 500,
    team_sizes: tuple[int, ...] = DEFAULT_TEAM_SIZES,
    methods: tuple[str, ...] = DEFAULT_METHODS,
    scenes: tuple[str, ...] = DEFAULT_SCENES,
    fig6_scene: str = "crossing",
    scene_steps: int | None = None,
    scene_episodes: int = 20,
    scene_jitter: float = 0.05,
    large: int = 100,
    large_episodes: int = 20,
    table5_frontend: str = "masac",
    backends: tuple[str, ...] | None = None,
    backend_options: dict[str, Any] | None = None,
    retime: tuple[float, ...] | None = None,
    command: str = "python -m experiments.evaluate",
    progress: bool = True,
    table5_only: bool = False,
) -> dict[str, Any]:
    """Everything in the module docstring; returns the ``results.json`` contents.

    Raises ``ValueError`` for unknown method, scene or back-end names (listing the valid ones) or
    bad counts, and ``FileNotFoundError`` for a run directory without checkpoints or a missing
    policy; both before any work.
    """
    import qp
    from masac_jax.planner import RETIME

    t_start = time.perf_counter()
    methods = tuple(validate_names("method", list(methods), METHODS))
    scenes = tuple(validate_names("scenario", list(scenes), FIXED_SCENES))
    validate_names("scenario", [fig6_scene], FIXED_SCENES)
    backends = tuple(validate_names("back-end", list(backends or qp.METHODS), qp.METHODS))
    counts = [("episodes", episodes), ("scene_episodes", scene_episodes)]
    if scene_steps is not None:
        counts.append(("scene_steps", scene_steps))
    counts += [("team size", n) for n in team_sizes]
    counts.append(("large_episodes", large_episodes))
    if large:
        counts.append(("large", large))
    for name, v in counts:
        if isinstance(v, bool) or not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    if table5_frontend not in methods:
        raise ValueError(
            f"--table5-frontend {table5_frontend!r} must be one of the evaluated methods "
            f"{list(methods)}"
        )

    from experiments.evaluation import check_run_dir

    runs = tuple(Path(r) for r in runs)
    seeds = {r: check_run_dir(r) for r in runs}  # fail fast, before any work
    if table5_only and not (Path(out) / "results.json").exists():
        raise FileNotFoundError(f"--table5-only: no results.json in --out {out} to update")

    import jax

    from envs import EnvParams
    from experiments import evaluation, figures
    from masac_jax.baselines.orca import WORLD_TUNED, world_config
    from masac_jax.evaluate import EVAL_SEED

    def say(msg: str) -> None:
        if progress:
            print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)

    wants_masac = {"masac", "masac_filtered"} & set(methods)
    masac = _masac_frontend(policy_dir, runs) if wants_masac else None
    base = masac[0].env_params(1) if masac is not None else EnvParams(num_robots=1)
    table3 = [make_case("random", base, n, episodes=episodes) for n in team_sizes]
    scene_cases = {
        c.name: c
        for c in (
            make_case(
                s, base, episode_length=scene_steps, episodes=scene_episodes, jitter=scene_jitter
            )
            for s in (fig6_scene, *scenes)
        )
    }
    fig6_case = next(iter(scene_cases.values()))
    table5 = [fig6_case, table3[0]]  # Fig. 6's jittered episodes, Table III's first team size
    learned = evaluation.learned_frontends(methods, runs)
    all_methods = evaluation.make_methods(methods, masac, base, learned)
    t5_method = next(m for m in all_methods if m.name == table5_frontend)
    if not t5_method.implemented:
        raise ValueError(f"--table5-frontend {table5_frontend!r} is not implemented yet")

    if table5_only:
        return _update_table5(
            Path(out), masac, t5_method, table5, backends, backend_options, retime, command, say
        )
    say(f"Table III and the fixed scenes: {[m.name for m in all_methods if m.implemented]}")
    cases, rollouts = evaluation.evaluate_methods(all_methods, [*table3, *scene_cases.values()])
    say(f"Table V: {list(backends)} on {table5_frontend}'s waypoints")
    t5_cases, rollouts = evaluation.evaluate_methods([t5_method], table5, rollouts)
    for name, entry in t5_cases.items():
        cases.setdefault(name, entry)
    res: dict[str, Any] = {
        "settings": {
            "command": command,
            "eval_seed": EVAL_SEED,
            "dt": float(base.dt),
            "safe_distance": float(base.safe_distance),
            "goal_radius": float(base.goal_radius),
            "orca_speed": float(world_config(base).max_speed),
            "world_tuned": dict(WORLD_TUNED),
            "masac": masac[1] if masac else None,
            "policy_info": masac[0].info if masac else None,
            "backend_options": dict(backend_options or {}),
            "retime": list(RETIME if retime is None else retime),
            "jax": jax.__version__,
        },
        "methods": {m.name: {"label": m.label, "implemented": m.implemented} for m in all_methods},
        "sections": {
            "table3": [c.name for c in table3],
            "scenes": list(scene_cases),
            "fig6": fig6_case.name,
            "fig7": [c.name for c in scene_cases.values() if c.scene_set in scenes],
            "table5": [c.name for c in table5],
        },
        "cases": cases,
        "runs": [],
        "learning_curves": [],
        "table5": {
            "frontend": t5_method.name,
            "label": t5_method.label,
            "cases": evaluation.smooth_with_backends(
                t5_method, table5, rollouts, backends, backend_options, retime
            ),
        },
    }
    if large and masac is not None:
        big = make_case("random", base, large, episodes=large_episodes)
        say(f"{large} robots: {large_episodes} scenes in one batched call")
        res["large"] = evaluation.large_team(next(m for m in all_methods if m.name == "masac"), big)
    for r in runs:
        say(f"Table III: {seeds[r]} seed(s) of {r}")
        res["runs"].append(evaluation.evaluate_seeds(r, seeds[r], table3))
        res["learning_curves"].append(evaluation.learning_curve(r))
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say("figures")
    fig6_path = out / f"fig6_{fig6_scene}.png"
    figures.fig6(res, rollouts, fig6_path)
    if res["sections"]["fig7"]:
        figures.fig7(res, rollouts, out / "fig7_generalization.png")
    if res["learning_curves"]:
        figures.fig4(res, out / "fig4_learning_curves.png")
    res["settings"]["runtime_s"] = time.perf_counter() - t_start
    res = _jsonable(res)
    _write_results(out, res)
    say(f"wrote {out / 'results.json'}, tables.md, {fig6_path.name}, fig7_generalization.png")
    return res


def _parser():
    import qp

    ap = parser("evaluate", __doc__)
    ap.add_argument("--out", type=Path, default=Path("out/eval"), help="output directory")
    ap.add_argument(
        "--runs",
        type=Path,
        nargs="+",
        default=(),
        help="multi-seed training run directories (any learners): every seed of each gets "
        "evaluated at its validation-chosen checkpoint, and a learned baseline without a shipped "
        "policy uses its run's validated seed",
    )
    ap.add_argument(
        "--policy-dir",
        type=Path,
        default=None,
        help="a Policy.save() directory used as MASAC (default: the shipped policy)",
    )
    ap.add_argument(
        "--episodes",
        type=int,
        default=None,
        help=f"random test scenes per team size (default 500; --quick: {QUICK['episodes']})",
    )
    ap.add_argument(
        "--team-sizes",
        default=",".join(map(str, DEFAULT_TEAM_SIZES)),
        help="comma-separated team sizes of Table III's random scenes (default "
        f"{','.join(map(str, DEFAULT_TEAM_SIZES))}; arenas of masac_jax.evaluate.random_case)",
    )
    ap.add_argument(
        "--methods",
        default=",".join(DEFAULT_METHODS),
        help=f"comma-separated, of {list(METHODS)} (default: all but scripted; "
        f"{', '.join(LEARNED_BASELINES)}: their shipped policies, else their runs of --runs, "
        "else empty rows)",
    )
    ap.add_argument(
        "--scenes",
        default=",".join(DEFAULT_SCENES),
        help=f"comma-separated fixed scenes of Fig. 7, of {list(FIXED_SCENES)}",
    )
    ap.add_argument(
        "--fig6-scene", default="crossing", help=f"the scene of Fig. 6, of {list(FIXED_SCENES)}"
    )
    ap.add_argument(
        "--scene-steps",
        type=int,
        default=None,
        help="episode length on the fixed scenes (default: the standard case's, "
        f"masac_jax.evaluate.CASES; --quick: {QUICK['scene_steps']})",
    )
    ap.add_argument(
        "--scene-episodes",
        type=int,
        default=None,
        help="jittered episodes per fixed scene (default 20; --quick: 2)",
    )
    ap.add_argument(
        "--scene-jitter",
        type=float,
        default=0.05,
        help="uniform noise (m) on the fixed scenes' starts and goals (default 0.05; 0: exact)",
    )
    ap.add_argument(
        "--large",
        type=int,
        default=None,
        help="a large team: MASAC on random scenes of this many robots at the 12-robot density, "
        "in one batched call, timed (default 100; 0: none; --quick: 0)",
    )
    ap.add_argument(
        "--large-episodes",
        type=int,
        default=None,
        help="scenes of the large team (default 20)",
    )
    ap.add_argument(
        "--table5-frontend",
        default="masac",
        help="the method whose waypoints Table V smooths (default masac)",
    )
    ap.add_argument(
        "--backends",
        default=None,
        help=f"comma-separated back-ends of Table V (default: all of {list(qp.METHODS)})",
    )
    add_solver(ap)
    ap.add_argument(
        "--quick", action="store_true", help=f"small fast run: {QUICK} unless given explicitly"
    )
    ap.add_argument(
        "--table5-only",
        action="store_true",
        help="measure Table V alone and write it into the results.json and tables.md already in "
        "--out (the rest kept as it was)",
    )
    ap.add_argument("--no-progress", action="store_true", help="print no progress lines")
    return ap


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else list(argv)
    a = _parser().parse_args(argv)

    def pick(value, key, full):
        return value if value is not None else (QUICK[key] if a.quick else full)

    try:
        team_sizes = tuple(int(n) for n in split_names(a.team_sizes))
    except ValueError:
        raise ValueError(
            f"--team-sizes must be comma-separated ints, got {a.team_sizes!r}"
        ) from None
    return run(
        out=a.out,
        runs=tuple(a.runs),
        policy_dir=a.policy_dir,
        episodes=pick(a.episodes, "episodes", 500),
        team_sizes=team_sizes,
        methods=tuple(split_names(a.methods)),
        scenes=tuple(split_names(a.scenes)),
        fig6_scene=a.fig6_scene,
        scene_steps=pick(a.scene_steps, "scene_steps", None),
        scene_episodes=pick(a.scene_episodes, "scene_episodes", 20),
        scene_jitter=a.scene_jitter,
        large=pick(a.large, "large", 100),
        large_episodes=pick(a.large_episodes, "large_episodes", 20),
        table5_frontend=a.table5_frontend,
        backends=tuple(split_names(a.backends)) if a.backends else None,
        backend_options=solver_options(a) or None,
        retime=retime_option(a).get("retime"),
        command=" ".join(["python -m experiments.evaluate", *argv]),
        progress=not a.no_progress,
        table5_only=a.table5_only,
    )


cli = command(main)


if __name__ == "__main__":
    cli()
