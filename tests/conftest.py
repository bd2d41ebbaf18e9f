"""Test-session setup, inherited by the subprocesses the tests start.

- One persistent XLA compilation cache (the same tiny programs are compiled by many tests).
- XLA's CPU back-end at optimization level 0. Most test programs are small and run a few times,
  so LLVM's optimization passes cost more than they save; the few tests whose programs run long
  (the learning checks, the finite-difference re-solves) compile those at the default level
  (``configs.OPTIMIZED``). Set ``XLA_FLAGS`` with a level to override.
- The longest test files first, so that ``pytest -n 2 --dist loadfile`` starts them at once
  instead of leaving one of them for the end.

Measured on the 2-core machine, ``make test``'s pytest command, back to back: 1122 s at the
default level (2053 s summed over the tests), 950 s at level 0 everywhere (1672 s), 648 s with
the three choices above (1224 s).
"""

from __future__ import annotations

import os
import tempfile

os.environ.setdefault("JAX_PLATFORMS", "cpu")
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", tempfile.mkdtemp(prefix="masac-jax-xla-"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0")
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_ENTRY_SIZE_BYTES", "0")
if "xla_backend_optimization_level" not in os.environ.get("XLA_FLAGS", ""):
    os.environ["XLA_FLAGS"] = (
        os.environ.get("XLA_FLAGS", "") + " --xla_backend_optimization_level=0"
    ).strip()

# Measured the longest (summed test time), longest first; the other files follow in their order.
LONGEST_FIRST = (
    "test_train_cli.py",
    "test_algos.py",
    "test_masac.py",
    "test_planner.py",
    "test_qp_grad.py",
    "test_experiments.py",
    "test_train_stages.py",
)


def pytest_collection_modifyitems(session, config, items) -> None:
    rank = {name: i for i, name in enumerate(LONGEST_FIRST)}
    items.sort(key=lambda item: rank.get(item.path.name, len(rank)))
