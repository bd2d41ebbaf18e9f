"""Orbax checkpoints of the whole (multi-seed) training state, with safe resume.

Keeps the latest ``keep_latest`` checkpoints and the best one by evaluation score, the success
rate minus the share of episodes with a collision (``AnyPreservationPolicy([LatestN, BestN])``).
Saves are synchronous, so a checkpoint that ``save`` returned from is on disk. Restoring checks
the stored config against the running one (a mismatch raises ``ValueError`` naming the fields)
and, if the newest checkpoint cannot be read, warns and falls back to the previous one; with
``quarantine=True`` (what resuming a run does) the unreadable step is moved aside to
``unreadable-step-N`` in the same directory, outside orbax's step naming, so it stays there for
inspection and training can write step N again.
"""

from __future__ import annotations

import shutil
import warnings
from pathlib import Path
from typing import Any

import jax
import orbax.checkpoint as ocp

from masac_jax.config import canonical_config_dict

__all__ = [
    "Checkpointer",
    "config_mismatch",
    "later_stage_fields",
    "resume_mismatch",
    "LATER_STAGE_FIELDS",
    "RESUMABLE_FIELDS",
]

# Fields that may change between a run and its resumption.
RESUMABLE_FIELDS = frozenset({"total_env_steps", "eval_every_chunks", "eval_episodes"})

# The later stages a resume may add to a run whose newest checkpoint lies before them, since the
# run with the stage had reached the same state there: the lane stage (``env.lane_fraction`` from
# ``lane_from_env_steps`` on) and the learning rates' cool-down (``lr_final_fraction`` from
# ``lr_decay_from_env_steps`` on).
LANE_STAGE_FIELDS = frozenset({"env.lane_fraction", "env.lane_jitter", "lane_from_env_steps"})
LR_STAGE_FIELDS = frozenset({"lr_final_fraction", "lr_decay_from_env_steps"})
LATER_STAGE_FIELDS = LANE_STAGE_FIELDS | LR_STAGE_FIELDS


def chunk_env_steps(config: dict[str, Any], step: int) -> int:
    """World-steps a run of ``config`` (a config dict) has taken after ``step`` chunks."""
    c = canonical_config_dict(config)
    per_chunk = c["iters_per_chunk"] * c["steps_per_iter"] * c["num_envs"]
    return c["warmup_env_steps"] + step * per_chunk


def later_stage_fields(saved: dict[str, Any], current: dict[str, Any], step: int) -> frozenset[str]:
    """The fields of ``LATER_STAGE_FIELDS`` that may differ between checkpoint ``step`` of
    ``saved`` and ``current``: those of each stage that ``saved`` did not have and that begins in
    ``current`` at or after the checkpoint's world-step, so the two runs agree up to it. The
    lane stage needs ``saved`` without lane scenes; the cool-down, ``saved`` at constant rates."""
    s, c = canonical_config_dict(saved), canonical_config_dict(current)
    at = chunk_env_steps(c, step)
    fields: frozenset[str] = frozenset()
    if s["env"]["lane_fraction"] == 0 and c["lane_from_env_steps"] >= at:
        fields |= LANE_STAGE_FIELDS
    if s["lr_final_fraction"] == 1 and c["lr_decay_from_env_steps"] >= at:
        fields |= LR_STAGE_FIELDS
    return fields


def config_mismatch(
    saved: dict[str, Any], current: dict[str, Any], prefix: str = "", source: str = "checkpoint"
) -> list[str]:
    """``name (SOURCE: saved, now: current)`` for every field whose value differs, with dotted
    names for nested fields (the fields of ``RESUMABLE_FIELDS`` excepted). A field that either
    dict lacks, added since it was written, counts at its default (``canonical_config_dict``):
    ``current`` may itself be an older run's ``config.json``, as ``load_policies`` reads it."""
    if not prefix:
        saved = canonical_config_dict(saved) if saved else saved
        current = canonical_config_dict(current) if current else current
    out = []
    for name in sorted(set(saved) | set(current)):
        if not prefix and name in RESUMABLE_FIELDS:
            continue
        a, b = saved.get(name), current.get(name)
        if isinstance(a, dict) and isinstance(b, dict):
            out += config_mismatch(a, b, prefix=f"{prefix}{name}.", source=source)
        elif a != b and not (isinstance(a, list | tuple) and list(a) == list(b or [])):
            out.append(f"{prefix}{name} ({source}: {a!r}, now: {b!r})")
    return out


def resume_mismatch(
    saved: dict[str, Any], current: dict[str, Any], step: int | None, source: str = "checkpoint"
) -> list[str]:
    """``config_mismatch`` less the fields of the later stages that ``current`` adds after
    checkpoint ``step`` (``later_stage_fields``; ``None``: no checkpoint, so none)."""
    diff = config_mismatch(saved, current, source=source)
    if not diff or step is None:
        return diff
    free = later_stage_fields(saved, current, step)
    return [d for d in diff if d.split(" ", 1)[0] not in free]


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

    def quarantine(self, step: int) -> Path:
        """Moves step ``step`` aside to ``unreadable-step-N`` (``-2``, ``-3``, ... if taken) in the
        checkpoint directory, where orbax no longer sees it; returns the new path. In a
        multi-process run only process 0 moves it."""
        target = self.directory / f"unreadable-step-{step}"
        k = 1
        while target.exists():
            k += 1
            target = self.directory / f"unreadable-step-{step}-{k}"
        if jax.process_index() == 0:
            shutil.move(self.directory / str(step), target)
        self.manager.reload()
        return target

    def restore(
        self,
        abstract_state: Any,
        meta: dict[str, Any],
        step: int | None = None,
        quarantine: bool = False,
    ) -> tuple[int, Any] | None:
        """The newest readable checkpoint (or ``step``) as ``(step, state)``; ``None`` if none.

        ``meta["config"]`` and ``meta["num_seeds"]`` must match the stored ones (but for a later
        stage that starts after the step, ``later_stage_fields``). An unreadable
        step is skipped with a warning and, with ``quarantine``, moved aside (``quarantine``).
        """
        steps = [step] if step is not None else sorted(self.steps(), reverse=True)
        local = jax.sharding.SingleDeviceSharding(jax.local_devices()[0])
        abstract = jax.tree.map(
            lambda a: jax.ShapeDtypeStruct(
                a.shape, a.dtype, sharding=getattr(a, "sharding", None) or local
            ),
            abstract_state,
        )

        def skip(s: int, what: str, err: Exception) -> None:
            moved = f"; moved to {self.quarantine(s).name}" if quarantine else ""
            warnings.warn(
                f"checkpoint {s} in {self.directory} is {what} ({err!r}){moved}; "
                "falling back to the previous one",
                stacklevel=3,
            )

        for s in steps:
            try:
                saved = self.read_meta(s)
            except Exception as err:  # unreadable: fall back to an older checkpoint
                skip(s, "unreadable", err)
                continue
            diff = resume_mismatch(saved.get("config", {}), meta["config"], s)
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
                skip(s, "corrupt", err)
                continue
            return s, restored["state"]
        return None

    def close(self) -> None:
        self.manager.close()

    def __enter__(self) -> Checkpointer:
        return self

    def __exit__(self, *exc: Any) -> None:
        self.close()
