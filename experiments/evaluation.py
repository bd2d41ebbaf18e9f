"""The evaluation: methods x cases, each method rolled out once per case, into one results dict.

Every method runs in the same world (``envs``) with the same scenes and the same reward (Eq. (13)
with the case's weights), through the one rollout loop ``masac_jax.evaluate.rollout``, so the rows
are comparable. The same rollouts give Table III's metrics, the figures' paths and, held at the
goal, the waypoints that Table V smooths with each back-end (``HybridPlanner.smooth``). Methods
and cases are data: a learned baseline is one more ``Method``, a team size one more ``Case``.
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import jax
import numpy as np

from experiments.cases import Case, env_overrides, scene_batch
from experiments.logs import read_rows
from experiments.paper import LEARNED_BASELINES, METHOD_NAMES
from experiments.reference import reference_summary

__all__ = [
    "Episodes",
    "Method",
    "check_run_dir",
    "evaluate_methods",
    "evaluate_seeds",
    "learned_frontends",
    "learning_curve",
    "make_methods",
    "run_algorithm",
    "smooth_with_backends",
    "summarize",
]


@dataclasses.dataclass(frozen=True)
class Method:
    """One row of the tables."""

    name: str
    """Key of the method in the results (``masac``, ``orca``, ...)."""
    label: str
    """Row label of the tables."""
    frontend: Any = None
    """The front-end (see ``masac_jax.frontends``); ``None``: not implemented yet, an empty row."""

    @property
    def implemented(self) -> bool:
        return self.frontend is not None


@dataclasses.dataclass(frozen=True)
class Episodes:
    """One method's rollouts of one case, on the host."""

    starts: np.ndarray
    """``[E, N, 2]``"""
    goals: np.ndarray
    """``[E, N, 2]``"""
    pos: np.ndarray
    """``[E, T+1, N, 2]`` positions, the start first."""
    reached: np.ndarray
    """``[E, T, N]`` within ``goal_radius`` after each step."""
    min_distance: np.ndarray
    """``[E, T]`` smallest pairwise distance after each step."""
    metrics: dict[str, np.ndarray]
    """``masac_jax.evaluate.episode_metrics`` of every episode, each ``[E]``."""


def make_methods(
    names: Sequence[str],
    masac: tuple[Any, str] | None,
    params: Any = None,
    learned: dict[str, tuple[Any, str]] | None = None,
) -> list[Method]:
    """Methods by name: ``masac`` is the given ``(front-end, label)``, ``masac_filtered`` its
    actions through ``masac_jax.safety.SafetyFilter`` (ORCA half-planes on each robot's own
    observation); a learned baseline of ``paper.LEARNED_BASELINES`` is its ``(front-end, label)``
    in ``learned`` (a shipped policy or a run's validated seed), an empty row without one; any
    other name of ``masac_jax.frontends.FRONTENDS`` is that front-end, built for the world
    ``params``. Raises ``ValueError`` for any other name, listing the valid ones."""
    from masac_jax.frontends import FRONTENDS, load_frontend

    learned = dict(learned or {})
    valid = (
        ("masac", "masac_filtered")
        + tuple(n for n in FRONTENDS if n not in ("pretrained", *LEARNED_BASELINES))
        + LEARNED_BASELINES
    )
    out = []
    for name in names:
        if name in ("masac", "masac_filtered") and masac is None:
            raise ValueError(f"method {name!r} needs a MASAC front-end")
        if name == "masac":
            out.append(Method(name, masac[1], masac[0]))
        elif name == "masac_filtered":
            from masac_jax.safety import SafetyFilter

            label = f"{masac[1]} + safety filter (ORCA half-planes on local observations)"
            out.append(Method(name, label, SafetyFilter(masac[0], params)))
        elif name in LEARNED_BASELINES:
            if name in learned:
                out.append(Method(name, learned[name][1], learned[name][0]))
            else:
                out.append(Method(name, METHOD_NAMES[name]))
        elif name in FRONTENDS and name != "pretrained":
            frontend, label = load_frontend(name, params)
            out.append(Method(name, label, frontend))
        else:
            raise ValueError(f"unknown method {name!r}; valid: {list(valid)}")
    return out


def learned_frontends(names: Sequence[str], runs: Sequence[Path]) -> dict[str, tuple[Any, str]]:
    """``{learner: (front-end, label)}`` for each learned baseline of ``names``: its shipped
    policy (``load_pretrained(name)``) where there is one, else the validation-chosen seed and
    checkpoint of the first run in ``runs`` trained by that learner; learners with neither are
    left out (their rows stay empty)."""
    from experiments.export_policy import select_on_validation
    from masac_jax.frontends import load_frontend, policy_label
    from masac_jax.policy import PRETRAINED, load_policy

    out: dict[str, tuple[Any, str]] = {}
    by_algo = {run_algorithm(r): r for r in reversed(list(runs))}
    for name in names:
        if name not in LEARNED_BASELINES:
            continue
        if name in PRETRAINED:
            out[name] = load_frontend(name)
        elif name in by_algo:
            run = by_algo[name]
            step, seed = select_on_validation(run)
            pol = load_policy(run, seed, step)
            out[name] = (pol, policy_label(pol, f"{run.name}, seed {seed}, chunk {step}"))
    return out


def run_algorithm(run_dir: Path) -> str:
    """The learner of a training run directory (its ``config.json``)."""
    return json.loads((Path(run_dir) / "config.json").read_text())["config"].get(
        "algorithm", "masac"
    )


def _run_info(run_dir: Path) -> dict[str, str]:
    """The fields every per-run result starts with: directory, learner and row label."""
    algo = run_algorithm(run_dir)
    return {
        "run_dir": str(run_dir),
        "algorithm": algo,
        "label": f"{METHOD_NAMES.get(algo, algo)}, {Path(run_dir).name}",
    }


def _rollout_keys(episodes: int) -> jax.Array:
    """The rollout keys of ``masac_jax.evaluate.evaluate``."""
    from masac_jax.evaluate import EVAL_SEED

    return jax.random.split(jax.random.PRNGKey(EVAL_SEED + 1), episodes)


def _episodes_fn(controller, params):
    """``(starts, goals, keys) -> (Rollout, metrics)`` batched over episodes."""
    from masac_jax.evaluate import episode_metrics, rollout

    def run(starts, goals, keys):
        r = jax.vmap(lambda s, g, k: rollout(controller, s, g, params, k))(starts, goals, keys)
        return r, jax.vmap(episode_metrics)(r)

    return run


def observed_world(frontend: Any, params: Any) -> Any:
    """``params`` with a ``Policy``'s ``env_fields`` (the world it observes); as given for any
    other front-end."""
    fields = getattr(frontend, "env_fields", None)
    return params.replace(**fields) if fields else params


def run_episodes(method: Method, case: Case) -> Episodes:
    """``method`` on every scene of ``case``, in one jitted program."""
    from masac_jax.frontends import as_controller

    starts, goals = scene_batch(case)
    params = observed_world(method.frontend, case.params)
    run = _episodes_fn(as_controller(method.frontend, params), params)
    r, m = jax.jit(run)(starts, goals, _rollout_keys(case.episodes))
    r, m = jax.tree.map(np.asarray, (r, m))
    return Episodes(starts, goals, r.pos, r.reached, r.min_distance, m)


def large_team(method: Method, case: Case) -> dict[str, Any]:
    """``method`` on every scene of a large-team ``case`` as one batched, jitted call: Table III's
    summary, the straight-line reference, and the wall times of compiling and of running it."""
    import time

    from masac_jax.frontends import as_controller

    starts, goals = scene_batch(case)
    keys = _rollout_keys(case.episodes)
    run = jax.jit(_episodes_fn(as_controller(method.frontend, case.params), case.params))
    t0 = time.perf_counter()
    compiled = run.lower(starts, goals, keys).compile()
    t1 = time.perf_counter()
    r, m = jax.block_until_ready(compiled(starts, goals, keys))
    t2 = time.perf_counter()
    r, m = jax.tree.map(np.asarray, (r, m))
    return {
        **case.describe(),
        "method": method.name,
        "label": method.label,
        "compile_s": t1 - t0,
        "run_s": t2 - t1,
        "device": jax.devices()[0].device_kind,
        "reference": reference_summary(starts, goals, case.params),
        "summary": summarize(Episodes(starts, goals, r.pos, r.reached, r.min_distance, m)),
    }


def _first_arrival(reached: np.ndarray, never: int | None = None) -> np.ndarray:
    """Steps to first arrival ``[..., N]`` of ``reached [..., T, N]`` (``never``, default ``T``,
    if never)."""
    t = reached.shape[-2]
    return np.where(reached.any(-2), reached.argmax(-2) + 1, t if never is None else never)


def summarize(ep: Episodes) -> dict[str, Any]:
    """Table III's aggregates of one method on one case, and episode 0 for the figures."""
    m = ep.metrics
    n = ep.pos.shape[-2]
    k = int(np.argmin(ep.min_distance[0])) + 1
    return {
        "success": float(np.mean(m["success"])),
        "reached_fraction": float(np.mean(m["reached_fraction"])),
        "total_distance": float(np.mean(m["total_distance"])),
        "total_time": float(np.mean(m["total_time"])),
        "average_time": float(np.mean(m["total_time"])) / n,
        "total_reward": float(np.mean(m["total_reward"])),
        "collisions": float(np.sum(m["collisions"])),
        "collision_episodes": float(np.mean(m["collision_episode"])),
        "min_distance": float(np.min(m["min_distance"])),
        "mean_min_distance": float(np.mean(m["min_distance"])),
        "episodes": int(np.size(m["success"])),
        "example": {
            "success": bool(m["success"][0]),
            "reached": int(ep.reached[0].any(0).sum()),
            "collisions": float(m["collisions"][0]),
            "min_distance": float(m["min_distance"][0]),
            "min_distance_step": k,
            "first_reach_step": _first_arrival(ep.reached[0]).tolist(),
        },
    }


def evaluate_methods(
    methods: Sequence[Method], cases: Sequence[Case], cache: dict | None = None
) -> tuple[dict[str, Any], dict[tuple[str, str], Episodes]]:
    """Every implemented method on every case: ``({case name: entry}, rollouts)``.

    An entry holds the case's settings, the straight-line reference and each method's summary;
    ``rollouts[(case name, method name)]`` the ``Episodes``. ``cache`` (a dict, updated) reuses
    rollouts of a case and method evaluated before. Raises ``ValueError`` for two different cases
    of one name.
    """
    cache = {} if cache is None else cache
    out: dict[str, Any] = {}
    seen: dict[str, Case] = {}
    for case in cases:
        if seen.setdefault(case.name, case) != case:
            raise ValueError(f"two different cases are named {case.name!r}")
        starts, goals = scene_batch(case)
        entry = {
            **case.describe(),
            "reference": reference_summary(starts, goals, case.params),
            "methods": {},
        }
        for method in methods:
            if not method.implemented:
                continue
            key = (case.name, method.name)
            if key not in cache:
                cache[key] = run_episodes(method, case)
            entry["methods"][method.name] = summarize(cache[key])
        out[case.name] = entry
    return out, cache


def check_run_dir(run_dir: Path) -> int:
    """Number of seeds of a training run directory; ``FileNotFoundError`` saying what to run
    when it cannot be evaluated."""
    from masac_jax.checkpoint import Checkpointer

    hint = f"train one with `python -m experiments.train --seeds S --out {run_dir}`"
    if not run_dir.is_dir():
        raise FileNotFoundError(f"--runs {run_dir}: no such directory ({hint})")
    cfg = run_dir / "config.json"
    if not cfg.exists():
        raise FileNotFoundError(
            f"--runs {run_dir} is not a training run directory: no config.json ({hint})"
        )
    ck_dir = run_dir / "checkpoints"
    steps = []
    if ck_dir.is_dir():
        with Checkpointer(ck_dir) as ck:
            steps = ck.steps()
    if not steps:
        raise FileNotFoundError(
            f"--runs {run_dir} has no checkpoints (looked in {ck_dir}): the run was stopped "
            f"before its first checkpoint; resume it with `python -m experiments.train --resume "
            f"--out {run_dir}` or pass a finished run"
        )
    return int(json.loads(cfg.read_text())["num_seeds"])


def evaluate_seeds(run_dir: Path, seeds: int, cases: Sequence[Case]) -> dict[str, Any]:
    """Every seed of a training run on each case, vmapped over seeds, at the checkpoint chosen
    on validation scenes (``export_policy.select_on_validation``: the best mean over seeds):
    the run's learner, checkpoint and, per case, each seed's summary and the spread (mean, std,
    min, max) over seeds."""
    from experiments.export_policy import select_on_validation
    from masac_jax.frontends import as_controller
    from masac_jax.policy import load_policies

    step, _ = select_on_validation(run_dir)
    pols = load_policies(run_dir, step)
    if len(pols) != seeds:
        raise ValueError(f"{run_dir}: {len(pols)} seeds in its checkpoints, expected {seeds}")
    p0 = pols[0]
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *[p.actor_params for p in pols])
    out: dict[str, Any] = {**_run_info(run_dir), "seeds": seeds, "chunk": step, "cases": {}}
    for case in cases:
        starts, goals = scene_batch(case)
        keys = _rollout_keys(case.episodes)
        # the same scenes, in the world the run's own policy observes and moves in
        params = case.params.replace(**p0.env_fields)

        def one(actor_params, params=params, starts=starts, goals=goals, keys=keys):
            pol = p0.with_params(actor_params)
            return _episodes_fn(as_controller(pol, params), params)(starts, goals, keys)

        r, m = jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(stacked))
        per_seed = [
            summarize(
                Episodes(
                    starts,
                    goals,
                    r.pos[s],
                    r.reached[s],
                    r.min_distance[s],
                    {k: v[s] for k, v in m.items()},
                )
            )
            for s in range(seeds)
        ]
        numeric = [k for k, v in per_seed[0].items() if isinstance(v, int | float)]
        out["cases"][case.name] = {"per_seed": per_seed, "spread": _spread(per_seed, numeric)}
    return out


def _spread(rows: Sequence[dict[str, Any]], keys: Sequence[str]) -> dict[str, dict[str, float]]:
    """Mean, std, min and max of each of ``keys`` over ``rows``."""
    out = {}
    for k in keys:
        vals = np.array([row[k] for row in rows], np.float64)
        out[k] = {
            "mean": float(vals.mean()),
            "std": float(vals.std()),
            "min": float(vals.min()),
            "max": float(vals.max()),
        }
    return out


def learning_curve(run_dir: Path) -> dict[str, Any]:
    """Validation success against world-steps for each seed of a training run (its
    ``eval.csv``: the deterministic policy on the validation scenes of the run's ``eval_cases``,
    drawn from ``VAL_SEED``), with the mean and std over seeds at each evaluation."""
    rows = read_rows(Path(run_dir) / "eval.csv")
    by_step: dict[float, dict[int, float]] = {}
    for r in rows:
        by_step.setdefault(float(r["env_steps"]), {})[int(r["seed"])] = float(r["success"])
    steps = sorted(by_step)
    seeds = sorted({s for v in by_step.values() for s in v})
    table = np.array([[by_step[t].get(s, np.nan) for s in seeds] for t in steps], np.float64)
    return {
        **_run_info(run_dir),
        "env_steps": steps,
        "per_seed": table.tolist(),
        "mean": np.nanmean(table, axis=1).tolist(),
        "std": np.nanstd(table, axis=1).tolist(),
    }


ACTION_SLACK = 1e-3
"""Relative slack of Table V's action and speed checks (the QP's own tolerance)."""


def smooth_with_backends(
    method: Method,
    cases: Sequence[Case],
    rollouts: dict[tuple[str, str], Episodes],
    backends: Sequence[str],
    backend_options: dict[str, Any] | None = None,
    retime: tuple[float, ...] | None = None,
) -> dict[str, Any]:
    """Table V: each back-end on ``method``'s waypoints (its rollouts of each case, held at the
    goal once reached), smoothed by ``HybridPlanner.smooth``: per case and back-end, the means of
    the metrics over robots and scenes, the separations, what the world's robots need to follow
    the plans (``qp.action_profile`` every 0.01 s: the peak per-axis action ``|a + (damping/dt)
    v| / max_accel`` and speed, and the shares of trajectories above the world's bounds), the
    solver's record and the scenes the planner stretched to be drivable (``time_scale > 1``; its
    stretch factors are ``retime``, default ``HybridPlanner``'s)."""
    import qp
    from masac_jax.planner import HybridPlanner, hold_at_goal

    out: dict[str, Any] = {}
    for case in cases:
        ep = rollouts[(case.name, method.name)]
        wp = np.asarray(jax.jit(jax.vmap(hold_at_goal))(ep.pos, ep.reached, ep.goals))
        rows = {}
        for b in backends:
            planner = HybridPlanner(
                method.frontend,
                backend=b,
                backend_options=backend_options,
                env=env_overrides(case.params),
                **({} if retime is None else {"retime": retime}),
            )
            res = planner.smooth(wp, ep.goals).to_numpy()
            row = {k: float(v.mean()) for k, v in res.backend.items()}
            act, speed = map(np.asarray, qp.action_profile(res.trajectory, case.params, 0.01))
            row.update(
                peak_action=float(act.max()),
                over_action=float(np.mean(act > 1 + ACTION_SLACK)),
                peak_speed=float(speed.max()),
                over_speed=float(np.mean(speed > case.params.max_speed * (1 + ACTION_SLACK))),
            )
            row.update(
                min_distance_smooth=float(res.min_distance_smooth.min()),
                min_distance_waypoints=float(res.min_distance_waypoints.min()),
                converged=float(res.status.converged.mean()),
                fallbacks=int(res.status.fallback.sum()),
                trajectories=int(res.status.fallback.size),
                max_violation=float(res.status.max_violation.max()),
                stretched=int(np.sum(res.time_scale > 1.0)),
                scenes=int(res.time_scale.size),
            )
            rows[b] = row
        out[case.name] = {**case.describe(), "backends": rows}
    return out
