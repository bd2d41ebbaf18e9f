"""Orbax checkpoints of the whole (multi-seed) training state, with safe resume.

Keeps the latest ``keep_latest`` checkpoints and the best one by evaluation score, the success
rate minus the share of episodes with a collision (``AnyPreservationPolicy([LatestN, BestN])``).
Saves are synchronous, so a checkpoint that ``save`` returned from is on disk. Restoring checks
the stored config against the running one (a mismatch raises ``ValueError`` naming the fields)
and, if the newest checkpoint cannot be read, warns and falls back to the previous one.
"""

from __future__ import annotations

import warnings
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

__all__ = ["Checkpointer", "config_mismatch", "RESUMABLE_FIELDS"]

# Fields that may change between a run and its resumption.
RESUMABLE_FIELDS = frozenset({"total_env_steps", "eval_every_chunks", "eval_episodes"})


def config_mismatch(saved: dict[str, Any], current: dict[str, Any], prefix: str = "") -> list[str]:
    """Dotted names of the fields whose values differ (resumable fields excepted)."""
    out = []
    for name in sorted(set(saved) | set(current)):
        if not prefix and name in RESUMABLE_FIELDS:
            continue
        a, b = saved.get(name), current.get(name)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_mismatch(a, b, prefix=f"{prefix}{name}.")
        elif a != b and not (isinstance(a, list | tuple) and list(a) == list(b or [])):
            out.append(f"{prefix}{name} (checkpoint: {a!r}, now: {b!r})")
    return out


class Checkpointer:
    """``save(step, state, meta, metrics)`` / ``restore(abstract_state, meta)`` in one directory."""

    def __init__(self, directory: str | Path, keep_latest: int = 3):
        self.directory = Path(directory).expanduser().absolute()
        policy = ocp.checkpoint_managers.AnyPreservationPolicy(
            [
                ocp.checkpoint_managers.LatestN(n=keep_latest),
                ocp.checkpoint_managers.BestN(
                    get_metric_fn=lambda m: m["eval_score"],
                    n=1,
                    keep_checkpoints_without_metrics=False,
                ),
            ]
        )
        options = ocp.CheckpointManagerOptions(
            preservation_policy=policy, enable_async_checkpointing=False, create=True
        )
        self.manager = ocp.CheckpointManager(self.directory, options=options)

    def save(self, step: int, state: Any, meta: dict[str, Any], metrics: dict[str, float]) -> None:
        self.manager.save(
            step,
            args=ocp.args.Composite(
                state=ocp.args.StandardSave(state), meta=ocp.args.JsonSave(meta)
            ),
            metrics=metrics,
            force=True,
        )
        self.manager.wait_until_finished()

    def steps(self) -> list[int]:
        return sorted(self.manager.all_steps())

    def read_meta(self, step: int) -> dict[str, Any]:
        return self.manager.restore(step, args=ocp.args.Composite(meta=ocp.args.JsonRestore()))[
            "meta"
        ]

    def restore(
        self, abstract_state: Any, meta: dict[str, Any], step: int | None = None
    ) -> tuple[int, Any] | None:
        """The newest readable checkpoint (or ``step``) as ``(step, state)``; ``None`` if none.

        ``meta["config"]`` and ``meta["num_seeds"]`` must match the stored ones.
        """
        steps = [step] if step is not None else sorted(self.steps(), reverse=True)
        local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        abstract = jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(
                a.shape, a.dtype, sharding=getattr(a, "sharding", None) or local
            ),
            abstract_state,
        )
        for s in steps:
            try:
                saved = self.read_meta(s)
            except Exception as err:  # unreadable: fall back to an older checkpoint
                warnings.warn(
                    f"checkpoint {s} in {self.directory} is unreadable ({err!r}); "
                    "falling back to the previous one",
                    stacklevel=2,
                )
                continue
            diff = config_mismatch(saved.get("config", {}), meta["config"])
            if saved.get("num_seeds") != meta["num_seeds"]:
                diff.append(
                    f"num_seeds (checkpoint: {saved.get('num_seeds')}, now: {meta['num_seeds']})"
                )
            if diff:
                raise ValueError(
                    f"checkpoint {s} in {self.directory} was written by another "
                    f"config; mismatched fields: {'; '.join(diff)}"
                )
            try:
                restored = self.manager.restore(
                    s, args=ocp.args.Composite(state=ocp.args.StandardRestore(abstract))
                )
            except Exception as err:
                warnings.warn(
                    f"checkpoint {s} in {self.directory} is corrupt ({err!r}); "
                    "falling back to the previous one",
                    stacklevel=2,
                )
                continue
            return s, restored["state"]
        return None

    def close(self) -> None:
        self.manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
