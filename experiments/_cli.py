"""What the experiment commands share: name lists, their validation, and one-line errors."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from pathlib import Path
from typing import Any

__all__ = [
    "CORRIDORS",
    "add_solver",
    "command",
    "command_line",
    "parser",
    "retime_option",
    "run_cli",
    "solver_options",
    "split_names",
    "validate_names",
    "write_json",
]


def parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """An argument parser for ``python -m experiments.PROG``: the first paragraph of ``doc`` as
    its description, the usage examples kept as written, and no abbreviated flags."""
    return argparse.ArgumentParser(
        prog=f"python -m experiments.{prog}",
        description=doc.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,
    )


def add_solver(ap: argparse.ArgumentParser) -> None:
    """``--solver admm|boxosqp|...`` (the QP solver of the ``min_snap_corridor`` back-end),
    ``--corridor world|paper`` (its rows: the world's dynamics and separation rows, or the
    paper's plain safety-zone QP) and ``--retime`` (the planner's stretch factors)."""
    import qp

    ap.add_argument(
        "--solver",
        choices=qp.SOLVERS,
        default=None,
        help="the QP solver of min_snap_corridor (default: qp.smooth's)",
    )
    ap.add_argument(
        "--corridor",
        choices=tuple(CORRIDORS),
        default="world",
        help="rows of min_snap_corridor: 'world' (default: the world's dynamics and the "
        "inter-robot separation rows) or 'paper' (the paper's plain safety-zone QP with its "
        "|v| <= 1, |a| <= 1 bounds)",
    )
    ap.add_argument(
        "--retime",
        type=float,
        nargs="*",
        default=None,
        metavar="FACTOR",
        help="stretch factors (> 1, increasing) tried on a scene with no drivable plan on the "
        "front-end's timing (default: HybridPlanner's, masac_jax.planner.RETIME; no factor: "
        "keep the front-end's timing)",
    )


CORRIDORS = {"world": {}, "paper": {"dynamics": False, "separation": False}}
"""The back-end options of each ``--corridor`` reading."""


def solver_options(args: argparse.Namespace) -> dict[str, Any]:
    """The back-end options ``--solver`` and ``--corridor`` ask for (none when not given)."""
    out = dict(CORRIDORS[getattr(args, "corridor", "world")])
    if args.solver:
        out["solver"] = args.solver
    return out


def retime_option(args: argparse.Namespace) -> dict[str, Any]:
    """``HybridPlanner``'s ``retime`` keyword as ``--retime`` gives it (none when not given)."""
    factors = getattr(args, "retime", None)
    return {} if factors is None else {"retime": tuple(factors)}


def split_names(value: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``."""
    return [v.strip() for v in value.split(",") if v.strip()]


def validate_names(kind: str, names: Sequence[str], valid: Sequence[str]) -> list[str]:
    """``names`` without repeats if every one is in ``valid``; otherwise ``ValueError`` listing
    the valid ones (also for an empty list)."""
    bad = [n for n in names if n not in valid]
    if bad:
        raise ValueError(f"unknown {kind} {', '.join(map(repr, bad))}; valid: {list(valid)}")
    if not names:
        raise ValueError(f"no {kind} given; valid: {list(valid)}")
    return list(dict.fromkeys(names))


def command_line(prog: str, argv: Sequence[str] | None = None) -> str:
    """The command a results file names: ``python -m experiments.PROG`` and ``argv`` (default:
    this process's arguments)."""
    import sys

    return " ".join([f"python -m experiments.{prog}", *(sys.argv[1:] if argv is None else argv)])


def write_json(path: str | Path, doc: dict[str, Any]) -> None:
    """``doc`` as a results file at ``path`` (its folder made if missing; one-space indent)."""
    import json

    Path(path).parent.mkdir(parents=True, exist_ok=True)
    Path(path).write_text(json.dumps(doc, indent=1) + "\n")


def run_cli(main: Callable[[list[str] | None], Any], argv: list[str] | None = None) -> Any:
    """``main(argv)`` for the command line: bad input (``ValueError``, ``FileNotFoundError``)
    exits with a one-line message instead of a traceback."""
    try:
        return main(argv)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None


def command(main: Callable[[list[str] | None], Any]) -> Callable[[list[str] | None], None]:
    """The ``cli(argv=None)`` of a tool: ``main`` with bad input as a one-line message."""

    def cli(argv: list[str] | None = None) -> None:
        run_cli(main, argv)

    cli.__doc__ = f"``{main.__module__}.main`` for the command line (see ``run_cli``)."
    return cli
