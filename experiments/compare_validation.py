"""Compares training runs on validation scenes: each seed at the checkpoint chosen on validation.

    python -m experiments.compare_validation RUN_DIR [RUN_DIR ...] --out FILE.json
    python -m experiments.compare_validation runs/a runs/b --out v.json --cases random3=500
    python -m experiments.compare_validation runs/a --failures --out v.json   # and why robots fail
    python -m experiments.compare_validation runs/a --average-last 2 --out v.json  # mean weights

For every run, the kept checkpoint ``export_policy.select_on_validation`` picks (the best mean
validation score over seeds) and every seed's deterministic policy there, evaluated on
validation scenes (``split="val"``, the key checkpoints are chosen on, disjoint from the test
scenes reports use) of each case (``masac_jax.evaluate.CASES``; default ``DEFAULT_CASES``).
Writes success and collision-episode share per seed, their means per run, and the command; with
``--failures`` also, per seed and case, the share of the robots that never reached their goal
and ended stalled or still moving (``masac_jax.evaluate.failure_metrics``), and the mean distance
those robots had left. This
is how the one-seed design variants of ``docs/training.md`` are compared with the shipped run
before any of them is evaluated on the test scenes.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from experiments._cli import command, command_line, parser, write_json
from experiments.export_policy import case_metrics, select_on_validation
from masac_jax.checkpoint import Checkpointer
from masac_jax.evaluate import CASES, STALL_SPEED, STALL_WINDOW
from masac_jax.policy import average_policies, load_policies

DEFAULT_CASES = {
    "random3": 500,
    "random6": 200,
    "random12": 100,
    "one_sided6": 50,
    "bilateral12": 50,
}
"""Validation episodes per case: random scenes of 3, 6 and 12 robots, jittered fixed scenes."""


def parse_cases(items: list[str] | None) -> dict[str, int]:
    """``NAME=EPISODES`` pairs as a dict; ``ValueError`` naming ``--cases`` on bad input."""
    if not items:
        return dict(DEFAULT_CASES)
    out = {}
    for item in items:
        name, _, n = item.partition("=")
        if name not in CASES or not n.isdigit() or int(n) < 1:
            raise ValueError(
                f"--cases takes NAME=EPISODES with NAME one of {sorted(CASES)} and EPISODES >= 1, "
                f"got {item!r}"
            )
        out[name] = int(n)
    return out


def _mean_rows(rows: list[dict], cases: dict[str, int], keys) -> dict:
    return {c: {k: round(float(np.mean([r[c][k] for r in rows])), 4) for k in keys} for c in cases}


def averaged_steps(run: Path, step: int, last: int) -> list[int]:
    """The ``last`` newest kept checkpoints of ``run`` up to and including ``step`` (fewer if
    the run kept fewer)."""
    with Checkpointer(run / "checkpoints") as ck:
        kept = ck.steps()
    return sorted(s for s in kept if s <= step)[-last:]


def compare(
    run_dirs: list[Path],
    cases: dict[str, int],
    failures: bool = False,
    average_last: int = 1,
    after: int = 0,
) -> dict:
    """``{"policies": {label: {case: [success, collision_episode]}}, "means": {...}}`` for
    every seed of every run at its validation-chosen checkpoint (3 decimals); with ``failures``
    also ``"failures"`` and ``"failure_means"`` (``case_metrics(..., failures=True)``, from the
    same rollouts), in the same layout. With ``average_last`` K > 1 each seed's policy is the
    mean of its actor parameters at the K newest kept checkpoints up to the chosen one
    (``average_policies``). ``after``: choose only among checkpoints past that chunk."""
    policies, means, fails, fail_means = {}, {}, {}, {}
    for run in run_dirs:
        step, _ = select_on_validation(run, after)
        steps = averaged_steps(run, step, average_last)
        per_step = [load_policies(run, s) for s in steps]
        seeds = [
            average_policies(list(p)) if len(p) > 1 else p[0] for p in zip(*per_step, strict=True)
        ]
        where = f"checkpoint chunk {step}"
        if len(steps) > 1:
            where = f"checkpoints chunks {', '.join(map(str, steps))} averaged"
        rows, frows = [], []
        for seed, pol in enumerate(seeds):
            row, fail = {}, {}
            for name, n in cases.items():
                m = case_metrics(pol, name, n, "val", failures)
                row[name] = [round(m["success"], 3), round(m["collision_episode"], 3)]
                if failures:
                    fail[name] = {
                        "stalled": round(m["stalled"], 4),
                        "moving": round(m["moving"], 4),
                        "distance_left": round(m["distance_left"], 3),
                    }
            label = f"{run} seed {seed}, {where}"
            policies[label] = row
            rows.append(row)
            print(f"{run} seed {seed} @ {where}: {row}", flush=True)
            if failures:
                fails[label] = fail
                frows.append(fail)
                print(f"  failures: {fails[label]}", flush=True)
        label = f"{run}, mean over {len(rows)} seeds"
        means[label] = {
            c: [round(float(np.mean([r[c][i] for r in rows])), 3) for i in (0, 1)] for c in cases
        }
        if failures:
            fail_means[label] = _mean_rows(frows, cases, ("stalled", "moving", "distance_left"))
    out = {"policies": policies, "means": means}
    if failures:
        out.update(failures=fails, failure_means=fail_means)
    return out


def _parser():
    ap = parser("compare_validation", __doc__)
    ap.add_argument("run_dirs", type=Path, nargs="+", help="training run directories")
    ap.add_argument("--out", type=Path, required=True, help="the JSON file to write (required)")
    ap.add_argument(
        "--cases",
        nargs="+",
        default=None,
        metavar="NAME=EPISODES",
        help=f"validation episodes per case (default: {DEFAULT_CASES})",
    )
    ap.add_argument(
        "--failures",
        action="store_true",
        help="also how the robots that never reached their goal ended: stalled or still moving",
    )
    ap.add_argument(
        "--average-last",
        type=int,
        default=1,
        metavar="K",
        help="each seed's policy is the mean of its actor parameters at the K newest kept "
        "checkpoints up to the chosen one (default 1: the chosen checkpoint alone)",
    )
    ap.add_argument(
        "--after",
        type=int,
        default=0,
        metavar="CHUNK",
        help="choose only among the checkpoints past this chunk, the part a continued run added "
        "(default 0: every kept checkpoint)",
    )
    return ap


def main(argv: list[str] | None = None) -> dict:
    args = _parser().parse_args(argv)
    cases = parse_cases(args.cases)
    if args.average_last < 1:
        raise ValueError(f"--average-last must be an int >= 1, got {args.average_last}")
    if args.after < 0:
        raise ValueError(f"--after must be an int >= 0 (a checkpoint chunk), got {args.after}")
    for run in args.run_dirs:
        if not (run / "config.json").exists():
            raise ValueError(f"run_dirs: {run} is not a training run directory (no config.json)")
    doc = {
        "what": "success and collision-episode share on validation scenes "
        "(masac_jax.evaluate.evaluate_case, split='val'), episodes per case: "
        + ", ".join(f"{c} {n}" for c, n in cases.items())
        + "; each seed at the checkpoint experiments.export_policy chose on the run's eval.csv"
        + (
            f", its actor parameters averaged over the {args.average_last} newest kept "
            "checkpoints up to that one"
            if args.average_last > 1
            else ""
        )
        + (f", among the checkpoints past chunk {args.after}" if args.after else "")
        + (
            "; failures: shares of the robots that never reached their goal and ended stalled "
            f"(mean speed over the last {STALL_WINDOW} steps below {STALL_SPEED} m/s) or still "
            "moving, mean distance left by such a robot (m)"
            if args.failures
            else ""
        ),
        "command": command_line("compare_validation", argv),
        **compare(args.run_dirs, cases, args.failures, args.average_last, args.after),
    }
    write_json(args.out, doc)
    print(f"wrote {args.out}")
    return doc


cli = command(main)


if __name__ == "__main__":
    cli()
