"""What the experiment commands share: name lists, their validation, and one-line errors."""

from __future__ import annotations

import argparse
from collections.abc import Callable, Sequence
from typing import Any

__all__ = ["parser", "run_cli", "split_names", "validate_names"]


def parser(prog: str, doc: str) -> argparse.ArgumentParser:
    """An argument parser for ``python -m experiments.PROG``: the first paragraph of ``doc`` as
    its description, the usage examples kept as written, and no abbreviated flags."""
    return argparse.ArgumentParser(
        prog=f"python -m experiments.{prog}",
        description=doc.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
        allow_abbrev=False,
    )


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


def run_cli(main: Callable[[list[str] | None], Any], argv: list[str] | None = None) -> Any:
    """``main(argv)`` for the command line: bad input (``ValueError``, ``FileNotFoundError``)
    exits with a one-line message instead of a traceback."""
    try:
        return main(argv)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None
