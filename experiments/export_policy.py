"""Exports one seed's actor from a training run as a small, self-contained policy directory.

    python -m experiments.export_policy RUN_DIR --out DIR [--seed S] [--step CHUNK]

Writes ``actor_params.npz``, ``policy.json`` and ``eval.json``: the deterministic policy's Table III
metrics on 100 test scenes of each of ``REPORT_CASES`` (random scenes of 3, 6 and 12 robots and
the jittered fixed scenes), drawn from the test key, disjoint from the validation scenes the run
selected on. By default the checkpoint is the kept one with the best validation score (the mean
over seeds of success minus collision share, the checkpointer's own criterion, read from the run's
``eval.csv``) and the seed the best one on validation at that checkpoint; for a MASAC run, the
demo's front-end, the best one there whose front-end passes ``make demo``'s scene
(``passes_demo``; ``--no-demo-gate``: the best seed there, as for the learned baselines).
``--out`` is required, so the shipped policy (``masac_jax/pretrained``) is replaced only when
asked for by name.
"""

from __future__ import annotations

import argparse
import json
from collections.abc import Callable
from pathlib import Path

import jax
import numpy as np

from experiments._cli import command, parser
from experiments.logs import read_rows
from masac_jax.checkpoint import Checkpointer
from masac_jax.evaluate import (
    CASES,
    Rollout,
    episode_metrics,
    evaluate_case,
    failure_metrics,
    summarize,
)
from masac_jax.policy import Policy, load_policy

REPORT_CASES = ("random3", "random6", "random12", "crossing", "one_sided6", "bilateral12")
"""The cases of ``eval.json`` (``masac_jax.evaluate.CASES``)."""


def case_metrics(
    policy: Policy, name: str, episodes: int, split: str, failures: bool = False
) -> dict[str, float]:
    """Table III metrics of ``policy``'s deterministic actions on ``episodes`` scenes of case
    ``name`` (``masac_jax.evaluate.CASES``) from the ``split`` key, in the policy's own world.
    ``failures`` adds, from the same rollouts, the shares of all robots that failed and ended
    ``stalled`` or still ``moving`` (``masac_jax.evaluate.failure_metrics``, mean over episodes)
    and the mean ``distance_left`` (m) of a failed robot (0 without one).

    The program is compiled once per policy architecture, world and case, with the actor
    parameters as its argument: every seed of a run (and every run of one preset) reuses it."""
    summary, per_episode = _case_program(policy, name, episodes, split, failures)(
        policy.actor_params
    )
    out = {k: float(v) for k, v in summary.items()}
    if failures:
        m = {k: np.asarray(v, np.float64) for k, v in per_episode.items()}
        out["stalled"] = float(m["stalled"].mean())
        out["moving"] = float(m["moving"].mean())
        out["distance_left"] = float(m["distance_left"].sum() / max(m["failed"].sum(), 1))
    return out


def _both_metrics(r: Rollout) -> dict[str, dict[str, jax.Array]]:
    return {"episode": episode_metrics(r), "failure": failure_metrics(r)}


_PROGRAMS: dict[tuple, Callable] = {}


def _case_program(policy: Policy, name: str, episodes: int, split: str, failures: bool):
    """``params -> (Table III means, failure metrics per episode or {})``, jitted, cached."""
    a = policy.actors
    arch = (a.kind, a.hidden, a.num_actors, a.log_std_min, a.log_std_max, a.action_range)
    key = (arch, tuple(sorted(policy.env_fields.items())), name, episodes, split, failures)
    if key not in _PROGRAMS:
        base = policy.env_params(CASES[name].num_robots)

        def program(params):
            controller = policy.with_params(params).controller
            if not failures:
                return evaluate_case(controller, name, base, episodes, split), {}
            m = evaluate_case(controller, name, base, episodes, split, True, _both_metrics)
            return summarize(m["episode"]), m["failure"]

        _PROGRAMS[key] = jax.jit(program)
    return _PROGRAMS[key]


def policy_report(policy: Policy, episodes: int = 100, split: str = "test") -> dict:
    """Table III metrics of ``policy`` on ``episodes`` scenes of each of ``REPORT_CASES``."""
    out = {}
    for name in REPORT_CASES:
        case = CASES[name]
        out[name] = case_metrics(policy, name, episodes, split)
        out[name].update(
            episodes=episodes,
            split=split,
            scenario=case.scenario,
            num_robots=case.num_robots,
            arena_half_size=case.arena_half_size,
            episode_length=case.episode_length,
            jitter=case.jitter,
        )
    return out


DEMO_SCENARIO = "crossing"
"""The scene ``make demo`` plans (``experiments.plan``'s default), un-jittered, with key 0."""


def passes_demo(policy: Policy) -> bool:
    """Whether ``policy``'s deterministic front-end, as ``make demo`` runs it (the planner's
    front-end in the scene's own arena, key 0; ``HybridPlanner.front_end``), brings every robot
    of ``DEMO_SCENARIO`` to its goal with no pair-step closer than ``safe_distance``."""
    from envs import scenarios
    from experiments.cases import draw_scene
    from masac_jax.planner import HybridPlanner

    n, h = scenarios.scenario_arena(DEMO_SCENARIO)
    key = jax.random.PRNGKey(0)
    starts, goals = draw_scene(DEMO_SCENARIO, key, n, h)
    m = HybridPlanner(policy, env={"arena_half_size": h}).front_end(starts, goals, key)["frontend"]
    return bool(m["success"] == 1.0) and int(m["collisions"]) == 0


def select_on_validation(
    run_dir: Path, after: int = 0, gate: Callable[[Policy], bool] | None = None
) -> tuple[int, int]:
    """``(step, seed)``: the kept checkpoint with the best mean validation score over seeds, and
    the best seed there (score: success minus collision share, as in ``eval.csv``). ``after``:
    only checkpoints past that chunk (a continued run's new part). ``gate`` (e.g.
    ``passes_demo``): the best seed at that checkpoint that passes it; the checkpoint stays the
    one the mean over seeds chose (the one every seed is evaluated at), and ``ValueError`` if no
    seed there passes."""
    if not isinstance(after, int) or after < 0:
        raise ValueError(f"after must be an int >= 0 (a checkpoint chunk), got {after!r}")
    with Checkpointer(run_dir / "checkpoints") as ck:
        steps = [s for s in ck.steps() if s > after]
    path = run_dir / "eval.csv"
    if not steps or not path.exists():
        raise FileNotFoundError(f"{run_dir}: no checkpoints or no eval.csv to select on")
    rows = read_rows(path)
    score: dict[int, dict[int, float]] = {}
    for r in rows:
        step = int(r["chunk"]) + 1  # eval.csv counts chunks from 0, checkpoints from 1
        if step in steps:
            sc = float(r["success"]) - float(r["collision_episode"])
            score.setdefault(step, {})[int(r["seed"])] = sc
    if not score:
        raise FileNotFoundError(f"{run_dir}: eval.csv has no row of a kept checkpoint {steps}")
    step = max(score, key=lambda s: (np.mean(list(score[s].values())), s))
    ranked = sorted(score[step], key=lambda k: (-score[step][k], k))
    if gate is None:
        return step, ranked[0]
    for seed in ranked:
        if gate(load_policy(run_dir, seed, step)):
            return step, seed
    raise ValueError(
        f"{run_dir}: no seed at the validation-chosen checkpoint (chunk {step}) passes the gate "
        f"{getattr(gate, '__name__', gate)}; pass --seed and --step to export one anyway, or "
        "--no-demo-gate"
    )


def _parser():
    ap = parser("export_policy", __doc__)
    ap.add_argument("run_dir", type=Path, help="a training run directory")
    ap.add_argument(
        "--seed", type=int, default=None, help="default: the best seed on validation there"
    )
    ap.add_argument(
        "--step",
        type=int,
        default=None,
        help="checkpoint (chunk); default: the best kept one on validation (mean over seeds)",
    )
    ap.add_argument(
        "--demo-gate",
        action=argparse.BooleanOptionalAction,
        default=None,
        help="without --seed and --step, the seed is the best on validation among those whose "
        f"front-end passes the demo's scene ({DEMO_SCENARIO}: every robot arrives, no "
        "collision; passes_demo); default: on for a MASAC run (the demo's front-end), off for "
        "the learned baselines",
    )
    ap.add_argument(
        "--out", type=Path, required=True, help="the policy directory to write (required)"
    )
    return ap


def main(argv: list[str] | None = None) -> dict:
    args = _parser().parse_args(argv)
    step, seed = args.step, args.seed
    if step is None or seed is None:
        from experiments.evaluation import run_algorithm

        on = run_algorithm(args.run_dir) == "masac" if args.demo_gate is None else args.demo_gate
        gate = passes_demo if on and step is None and seed is None else None
        best_step, best_seed = select_on_validation(args.run_dir, gate=gate)
        step = best_step if step is None else step
        seed = best_seed if seed is None else seed
    policy = load_policy(args.run_dir, seed, step)
    report = policy_report(policy)
    policy.save(args.out)
    run_cfg = json.loads((args.run_dir / "config.json").read_text())["config"]
    (args.out / "eval.json").write_text(
        json.dumps(
            {
                "source": {**policy.info, "run_dir": args.run_dir.name},
                "train_config": run_cfg,
                "metrics": report,
            },
            indent=2,
        )
    )
    print(
        f"exported {args.run_dir} seed {policy.info['seed']} "
        f"(chunk {policy.info['chunk']}) to {args.out}:"
    )
    for name, r in report.items():
        print(
            f"  {name}: success {r['success']:.3f}, collision episodes "
            f"{r['collision_episode']:.3f}, pair-steps {r['collisions']:.0f}"
        )
    return report


cli = command(main)


if __name__ == "__main__":
    cli()
