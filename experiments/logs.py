"""The per-chunk CSV logs of a training run (``metrics.csv``, ``eval.csv``): one reader, one
writer, and the truncation a resume needs. Every row carries its ``chunk`` (counted from 0; the
checkpoint written after chunk ``c`` is number ``c + 1``) and ``seed``."""

from __future__ import annotations

import csv
from pathlib import Path
from typing import Any

__all__ = ["read_rows", "truncate_rows", "write_rows"]


def read_rows(path: str | Path) -> list[dict[str, str]]:
    """The rows of a log, as written (strings)."""
    with open(path, newline="") as f:
        return list(csv.DictReader(f))


def write_rows(path: Path, rows: list[dict[str, Any]], mode: str = "a") -> None:
    """Appends ``rows`` (``mode="a"``, the header only if the file is new) or rewrites the file
    with them (``"w"``; no rows removes it)."""
    if not rows:
        if mode == "w":
            path.unlink(missing_ok=True)
        return
    new = mode == "w" or not path.exists()
    with open(path, mode, newline="") as f:
        w = csv.DictWriter(f, fieldnames=list(rows[0]))
        if new:
            w.writeheader()
        w.writerows(rows)


def truncate_rows(path: Path, before_chunk: int) -> None:
    """Keeps the rows whose chunk precedes ``before_chunk``."""
    if path.exists():
        rows = [r for r in read_rows(path) if int(r["chunk"]) < before_chunk]
        write_rows(path, rows, mode="w")
