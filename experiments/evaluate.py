"""Section IV of the paper: Table III, Fig. 6, the 6- and 12-robot scenes (Fig. 7) and Table V.

    python -m experiments.evaluate                       # the shipped policy, full run
    python -m experiments.evaluate --runs runs/NAME      # plus every seed of a training run
    python -m experiments.evaluate --policy-dir DIR      # a Policy.save() directory as MASAC
    python -m experiments.evaluate --quick               # a few episodes (smoke test)

Writes into ``--out`` (default ``out/eval``):

- ``tables.md``: Table III on ``--episodes`` random 3-robot scenes drawn from the fixed evaluation
  key ``masac_jax.evaluate.EVAL_SEED`` (disjoint from every training key) for ORCA (plain defaults
  and ``WORLD_TUNED``), MASAC (the front-end policy, and each seed of ``--runs``: mean and spread
  over seeds), empty rows for the learned baselines not implemented yet (MADDPG, MATD3, MAAC) and a
  physical reference row; the fixed scenes (``one_sided`` 6 robots, ``bilateral`` 12 robots) for
  MASAC against ORCA; the crossing scene of Fig. 6; Table V (the four back-ends on MASAC's
  front-end waypoints of the crossing scene and averaged over random scenes);
- ``results.json``: every number of the tables (per seed for ``--runs``) and the settings;
- ``fig6_crossing.png``: the 3-robot crossing scene for each method side by side, with a bar
  chart of the minimum pairwise distances;
- ``fig7_generalization.png``: the 6- and 12-robot scenes for MASAC and ORCA, with bar charts of
  total distance and average time.

Every method runs in the same world (``envs``) with the same scenes and the same reward
(Eq. (13) with the world's default weights), so the rows are comparable. ORCA reads the full
state (perfect sensing); MASAC reads only its local observations.
"""

from __future__ import annotations

import argparse
import json
import math
import sys
import time
from pathlib import Path
from typing import Any

import numpy as np

__all__ = [
    "BASELINES_TODO",
    "FIXED_SCENES",
    "cli",
    "METHODS",
    "main",
    "run",
    "straight_line_reference",
    "validate_names",
]

METHODS = ("masac", "orca", "orca_tuned")
"""Implemented methods (``--methods``)."""
BASELINES_TODO = ("maddpg", "matd3", "maac")
"""Learned baselines of the paper that are not implemented yet: empty rows, never numbers."""
LABELS = {
    "orca": "ORCA (RVO2 defaults, perfect sensing)",
    "orca_tuned": "ORCA (WORLD_TUNED, perfect sensing)",
    "masac": "MASAC",
    "maddpg": "MADDPG",
    "matd3": "MATD3",
    "maac": "MAAC",
}
SHORT = {"orca": "ORCA", "orca_tuned": "ORCA tuned", "masac": "MASAC"}
COLORS = {"masac": "tab:orange", "orca": "tab:blue", "orca_tuned": "tab:cyan"}
FIXED_SCENES = ("crossing", "one_sided", "bilateral", "circle_swap")
"""Scenes accepted by ``--scenes`` and ``--fig6-scene`` (``random`` is Table III's distribution)."""
DEFAULT_SCENES = ("one_sided", "bilateral")

QUICK = {"episodes": 8, "table5_scenes": 3, "scene_steps": 60}
"""``--quick``: the settings of a small fast run (the test suite's)."""

# Table V of the paper (its discretization is not given): comfort, smooth, energy, L_distance.
PAPER_TABLE_V = {
    "polyline": (1.053e-2, -28.955, 5.489, 2.081),
    "cubic_spline": (1.886e-5, -51.558, 14.298, 2.945),
    "min_snap": (1.501e-5, -109.914, 0.278, 2.945),
    "min_snap_corridor": (1.201e-6, -107.171, 0.018, 2.824),
}
BACKEND_LABELS = {
    "polyline": "Original waypoints (polyline)",
    "cubic_spline": "Cubic spline",
    "min_snap": "Minimal snap",
    "min_snap_corridor": "Ours (minimal snap + safety zone)",
}
# Table III of the paper: distance, time, reward, collisions, success (%).
PAPER_TABLE_III = {
    "orca": ("1.928", "114.538", "-", "10(9049)", "73.627%"),
    "matd3": ("3.497", "124.013", "-28.804", "25(9673)", "92.301%"),
    "maac": ("3.209", "123.679", "-33.695", "14(9647)", "92.051%"),
    "masac": ("2.969", "118.897", "-39.545", "2(9274)", "93.592%"),
}
PAPER_FIG6_MIN_DISTANCE = {"orca": 0.301, "masac": 0.311, "matd3": 0.269, "maac": 0.564}


# --------------------------------------------------------------------------- inputs
def validate_names(kind: str, names: list[str], valid: tuple[str, ...]) -> list[str]:
    """``names`` if every one is in ``valid``; otherwise ``ValueError`` listing the valid ones."""
    bad = [n for n in names if n not in valid]
    if bad:
        raise ValueError(f"unknown {kind} {', '.join(map(repr, bad))}; valid: {list(valid)}")
    if not names:
        raise ValueError(f"no {kind} given; valid: {list(valid)}")
    return list(dict.fromkeys(names))


def _split(value: str) -> list[str]:
    return [v.strip() for v in value.split(",") if v.strip()]


def _check_run_dir(run_dir: Path) -> int:
    """Number of seeds of a training run directory; a clear error if it cannot be evaluated."""
    hint = f"train one with `python -m experiments.train --seeds S --out {run_dir}`"
    if not run_dir.is_dir():
        raise FileNotFoundError(f"--runs {run_dir}: no such directory ({hint})")
    cfg = run_dir / "config.json"
    if not cfg.exists():
        raise FileNotFoundError(
            f"--runs {run_dir} is not a training run directory: no config.json ({hint})"
        )
    from masac_jax.checkpoint import Checkpointer

    ck_dir = run_dir / "checkpoints"
    steps = []
    if ck_dir.is_dir():
        ck = Checkpointer(ck_dir)
        steps = ck.steps()
        ck.close()
    if not steps:
        raise FileNotFoundError(
            f"--runs {run_dir} has no checkpoints (looked in {ck_dir}): the run was stopped "
            f"before its first checkpoint; resume it with `python -m experiments.train --resume "
            f"--out {run_dir}` or pass a finished run"
        )
    return int(json.loads(cfg.read_text())["num_seeds"])


def _load_frontend(policy_dir: Path | None, runs: Path | None):
    """The MASAC front-end policy and its label: ``--policy-dir``, else the shipped policy,
    else the best seed of ``--runs``."""
    from masac_jax.policy import PRETRAINED_DIR, Policy, load_policy, load_pretrained

    if policy_dir is not None:
        if not (Path(policy_dir) / "policy.json").exists():
            raise FileNotFoundError(
                f"--policy-dir {policy_dir}: no policy.json (a directory written by Policy.save)"
            )
        return Policy.load(policy_dir), f"MASAC ({Path(policy_dir).name})"
    if (PRETRAINED_DIR / "policy.json").exists():
        return load_pretrained(), "MASAC (shipped policy)"
    if runs is not None:
        pol = load_policy(runs)
        return pol, f"MASAC ({Path(runs).name}, best seed {pol.info['seed']})"
    raise FileNotFoundError(
        f"no shipped policy in {PRETRAINED_DIR} (policy.json); pass --policy-dir DIR (a "
        f"Policy.save directory) or --runs RUN_DIR, or leave masac out of --methods"
    )


# --------------------------------------------------------------------------- reference
def _full_accel_steps(length: np.ndarray, accel: np.ndarray, params, radius: float) -> np.ndarray:
    """Steps of a 1-D drive at constant acceleration ``accel`` (m/s^2) from rest until the
    remaining distance ``length - s`` is below ``radius``, with the world's damping and speed cap
    (``w' = min((1 - damping) w + accel dt, max_speed)``, ``s' = s + w' dt``); at least 1."""
    dt, damp, vmax = float(params.dt), float(params.damping), float(params.max_speed)
    w = np.zeros_like(length)
    s = np.zeros_like(length)
    steps = np.zeros(length.shape, np.int64)
    k = 0
    while (steps == 0).any():
        k += 1
        if k > 100_000:  # unreachable for any valid world; guards an infinite loop
            raise RuntimeError("straight-line reference did not converge")
        w = np.minimum((1.0 - damp) * w + accel * dt, vmax)
        s = s + w * dt
        steps = np.where((steps == 0) & (np.abs(length - s) < radius), k, steps)
    return steps


def straight_line_reference(starts: Any, goals: Any, params) -> dict[str, np.ndarray]:
    """The physical reference of Table III, per scene (``starts``/``goals`` ``[E, N, 2]``).

    ``steps`` ``[E, N]``: every robot drives its straight line from rest at full acceleration,
    ignoring the others, exactly in the world's dynamics: the action is the direction scaled so
    that its larger component is 1 (the per-axis clip), i.e. acceleration ``max_accel /
    max(|u_x|, |u_y|)`` along the line, with the damping and the speed cap; the count is the first
    step within ``goal_radius`` (the metric's convention). ``axis_bound`` ``[E, N]`` is a bound no
    controller can beat: the dominant axis alone must cover ``max(|dx|, |dy|) - goal_radius`` with
    at most ``max_accel`` along it. ``distance`` ``[E, N]``: ``max(|goal - start| - goal_radius,
    0)``, the shortest path into the goal disc.
    """
    s = np.asarray(starts, np.float64)
    g = np.asarray(goals, np.float64)
    d = g - s
    length = np.linalg.norm(d, axis=-1)
    u = d / np.where(length > 0, length, 1.0)[..., None]
    dominant = np.abs(u).max(axis=-1)
    accel = float(params.max_accel) / np.where(dominant > 0, dominant, 1.0)
    radius = float(params.goal_radius)
    steps = _full_accel_steps(length, accel, params, radius)
    axis_len = np.abs(d).max(axis=-1)
    axis = _full_accel_steps(
        axis_len, np.full_like(axis_len, float(params.max_accel)), params, radius
    )
    return {
        "steps": steps,
        "axis_bound": np.minimum(axis, steps),
        "distance": np.maximum(length - radius, 0.0),
    }


# --------------------------------------------------------------------------- evaluation
def _controller(method: str, params, policy):
    from masac_jax.orca import WORLD_TUNED, ORCAController

    if method == "masac":
        return policy.controller
    orca = ORCAController(params) if method == "orca" else ORCAController(params, **WORLD_TUNED)
    return lambda key, obs, state: orca(key, obs, state, params)


def _summary(m: dict[str, np.ndarray]) -> dict[str, float]:
    """Table III aggregates of per-episode metrics ``[E]``."""
    return {
        "total_distance": float(np.mean(m["total_distance"])),
        "total_time": float(np.mean(m["total_time"])),
        "total_reward": float(np.mean(m["total_reward"])),
        "collisions": float(np.sum(m["collisions"])),
        "collision_episodes": float(np.mean(m["collision_episode"])),
        "success": float(np.mean(m["success"])),
        "reached_fraction": float(np.mean(m["reached_fraction"])),
        "min_distance": float(np.min(m["min_distance"])),
        "mean_min_distance": float(np.mean(m["min_distance"])),
        "episodes": int(np.size(m["success"])),
    }


def _eval_table3(methods, params, policy, episodes):
    import jax

    from masac_jax.evaluate import evaluate

    out = {}
    for method in methods:
        ctrl = _controller(method, params, policy)
        per_ep = jax.jit(lambda c=ctrl: evaluate(c, params, episodes, per_episode=True))()
        out[method] = _summary(jax.tree.map(np.asarray, per_ep))
    return out


def _eval_run(run_dir: Path, seeds: int, params, episodes: int) -> dict[str, Any]:
    """Every seed of a training run on Table III's scenes, in one vmapped program."""
    import jax

    from masac_jax.evaluate import evaluate
    from masac_jax.policy import Policy, load_policy

    pols = [load_policy(run_dir, seed=s) for s in range(seeds)]
    p0 = pols[0]
    stacked = jax.tree.map(lambda *xs: np.stack(xs), *[p.actor_params for p in pols])

    def one(actor_params):
        pol = Policy(actor_params, p0.actor_hidden, p0.obs_params, p0.log_std_min, p0.log_std_max)
        return evaluate(pol.controller, params, episodes, per_episode=True)

    per = jax.tree.map(np.asarray, jax.jit(jax.vmap(one))(stacked))
    per_seed = [_summary({k: v[s] for k, v in per.items()}) for s in range(seeds)]
    spread = {}
    for k in per_seed[0]:
        vals = np.array([r[k] for r in per_seed], np.float64)
        spread[k] = {
            "mean": float(vals.mean()),
            "std": float(vals.std()),
            "min": float(vals.min()),
            "max": float(vals.max()),
        }
    return {
        "run_dir": str(run_dir),
        "seeds": seeds,
        "chunk": p0.info.get("chunk"),
        "per_seed": per_seed,
        "spread": spread,
    }


def _scene_params(name: str, steps: int, policy):
    from envs import EnvParams, scenarios

    n, h = scenarios.scenario_arena(name)
    over = {"arena_half_size": h, "episode_length": steps}
    return policy.env_params(n, **over) if policy is not None else EnvParams(num_robots=n, **over)


def _eval_scene(name: str, methods, steps: int, policy) -> dict[str, Any]:
    """One deterministic episode of each method on a fixed scene: metrics and positions."""
    import jax

    from envs import scenarios
    from masac_jax.evaluate import EVAL_SEED, episode_metrics, rollout

    params = _scene_params(name, steps, policy)
    starts, goals = scenarios.get(name)()
    key = jax.random.PRNGKey(EVAL_SEED + 2)
    out = {
        "num_robots": params.num_robots,
        "arena_half_size": float(params.arena_half_size),
        "steps": steps,
        "starts": np.asarray(starts),
        "goals": np.asarray(goals),
        "methods": {},
    }
    for method in methods:
        ctrl = _controller(method, params, policy)

        @jax.jit
        def go(s, g, k, c=ctrl, p=params):
            r = rollout(c, s, g, p, k)
            return r, episode_metrics(r)

        r, m = jax.tree.map(np.asarray, go(starts, goals, key))
        n = params.num_robots
        reached = r.reached.any(axis=0)
        first = np.where(reached, r.reached.argmax(axis=0) + 1, steps)
        md = r.min_distance
        out["methods"][method] = {
            "total_distance": float(m["total_distance"]),
            "average_time": float(m["total_time"]) / n,
            "total_time": float(m["total_time"]),
            "success": float(m["success"]),
            "reached": int(reached.sum()),
            "collisions": float(m["collisions"]),
            "min_distance": float(m["min_distance"]),
            "min_distance_step": int(np.argmin(md)) + 1,
            "total_reward": float(m["total_reward"]),
            "first_reach_step": first.tolist(),
            "pos": r.pos,  # [T+1, N, 2] for the figures (dropped from the JSON)
        }
    return out


def _table5(policy, backends, scenes: int, fig6_scene: str) -> dict[str, Any]:
    """Table V: each back-end on MASAC's front-end waypoints of ``fig6_scene`` (scene 0 of the
    batch) and of ``scenes`` random evaluation scenes, one planner program per back-end."""
    import jax
    import jax.numpy as jnp

    from envs import scenarios
    from masac_jax.evaluate import EVAL_SEED, eval_scenes
    from masac_jax.planner import HybridPlanner

    n, h = scenarios.scenario_arena(fig6_scene)
    params = policy.env_params(n, arena_half_size=h)
    s0, g0 = scenarios.get(fig6_scene)()
    s, g = eval_scenes(policy.env_params(n), scenes)
    starts = jnp.concatenate([s0[None], s])
    goals = jnp.concatenate([g0[None], g])
    out = {
        "fixed_scene": fig6_scene,
        "random_scenes": scenes,
        "episode_length": int(params.episode_length),
        "backends": {},
    }
    for b in backends:
        planner = HybridPlanner(policy, backend=b, env={"arena_half_size": h})
        res = planner.plan(starts, goals, jax.random.PRNGKey(EVAL_SEED + 3))
        bk = {k: np.asarray(v) for k, v in res.backend.items()}  # [1+S, N]
        st = res.status
        conv = np.asarray(st.converged)
        fb = np.asarray(st.fallback)
        viol = np.asarray(st.max_violation)
        smooth = np.asarray(res.min_distance_smooth)
        wps = np.asarray(res.min_distance_waypoints)

        def part(sel, bk=bk, conv=conv, fb=fb, viol=viol, smooth=smooth, wps=wps):
            row = {k: float(v[sel].mean()) for k, v in bk.items()}
            row.update(
                min_distance_smooth=float(smooth[sel].min()),
                min_distance_waypoints=float(wps[sel].min()),
                converged=float(conv[sel].mean()),
                fallbacks=int(fb[sel].sum()),
                trajectories=int(fb[sel].size),
                max_violation=float(viol[sel].max()),
            )
            return row

        out["backends"][b] = {"fixed": part(slice(0, 1)), "random": part(slice(1, None))}
    return out


# --------------------------------------------------------------------------- tables
def _f(x: float | None, fmt: str = ".3f") -> str:
    if x is None or (isinstance(x, float) and not math.isfinite(x)):
        return "–"
    return format(x, fmt)


def _pm(sp: dict[str, float], fmt: str = ".3f", scale: float = 1.0) -> str:
    return f"{sp['mean'] * scale:{fmt}} ± {sp['std'] * scale:{fmt}}"


def _table3_md(res: dict[str, Any]) -> str:
    t3 = res["table3"]
    ep = res["settings"]["episodes"]
    steps = res["settings"]["episode_length"]
    head = (
        f"### Table III: {ep} random 3-robot scenes (evaluation seed {res['settings']['eval_seed']}"
        f", {steps}-step episodes)\n\n"
        "| Method | Avg total distance (m) | Avg total time (steps) | Avg total reward | "
        "Collisions: pair-steps (episodes with any) | Success rate | Min distance (m) |\n"
        "|---|---|---|---|---|---|---|"
    )
    lines = [head]
    for row in t3["rows"].values():
        label = row["label"]
        if row.get("not_implemented"):
            lines.append(f"| {label} | not implemented yet | | | | | |")
            continue
        m = row["metrics"]
        lines.append(
            f"| {label} | {m['total_distance']:.3f} | {m['total_time']:.2f} | "
            f"{m['total_reward']:.2f} | {m['collisions']:.0f} ({100 * m['collision_episodes']:.0f}"
            f"%) | {100 * m['success']:.1f}% | {m['min_distance']:.3f} |"
        )
    run = t3.get("run")
    if run is not None:
        sp = run["spread"]
        lines.append(
            f"| MASAC, {Path(run['run_dir']).name}: mean ± std over {run['seeds']} seed(s) | "
            f"{_pm(sp['total_distance'])} | {_pm(sp['total_time'], '.2f')} | "
            f"{_pm(sp['total_reward'], '.2f')} | {_pm(sp['collisions'], '.1f')} "
            f"({_pm(sp['collision_episodes'], '.0f', 100)}%) | {_pm(sp['success'], '.1f', 100)}% | "
            f"{_pm(sp['min_distance'])} |"
        )
    ref = t3["reference"]
    lines.append(
        f"| Physical reference: straight line at full acceleration, others ignored | "
        f"{ref['total_distance']:.3f} | {ref['total_time']:.2f} | – | – | "
        f"{100 * ref['feasible']:.1f}% feasible | – |"
    )
    notes = [
        "",
        "Avg total distance: path length summed over the robots up to each one's first arrival "
        "(the whole path if it never arrives). Avg total time: steps to first arrival summed over "
        f"the robots ({steps} if a robot never arrives), averaged over the scenes; one step is "
        f"{res['settings']['dt']} s. Reward: Eq. (13) with the world's default weights for every "
        "method, summed over robots and steps. Collisions: robot-pair-steps closer than "
        f"safe_distance = {res['settings']['safe_distance']} m over all scenes, and in brackets "
        "the share of scenes with any. Success: every robot within goal_radius at some step. Min "
        "distance: the smallest centre distance over all scenes.",
        "",
        "Physical reference: every robot alone drives its straight line from rest at full "
        "acceleration (the direction scaled so that its larger component saturates the per-axis "
        "action clip), with the world's damping and speed cap, until it is within goal_radius; "
        f"time capped at {steps} like the metric (uncapped: {ref['total_time_uncapped']:.2f}); "
        "distance: straight-line length minus goal_radius. 'Feasible': share of scenes where every "
        "robot can arrive within the episode at all. A controller may leave the line to enter the "
        "goal disc a little earlier; the dominant-axis bound, which no controller beats, is "
        f"{ref['axis_bound_time']:.2f}.",
        "",
        f"ORCA runs in the same double-integrator world: its velocity is tracked by an "
        f"acceleration command, and its speed disc is the world's terminal speed under full "
        f"acceleration along an axis, max_accel dt / damping = {res['settings']['orca_speed']:.2f} "
        f"m/s (a learned policy saturating both axes reaches "
        f"{res['settings']['orca_speed'] * math.sqrt(2):.2f} m/s along a diagonal). "
        "WORLD_TUNED = "
        + ", ".join(f"{k}={v}" for k, v in res["settings"]["world_tuned"].items())
        + ". MADDPG, MATD3 and MAAC are not implemented yet: their rows stay empty.",
    ]
    if run is not None:
        lines.append("")
        lines.append(f"Per seed of {run['run_dir']} (checkpoint chunk {run['chunk']}):")
        lines.append("")
        lines.append(
            "| Seed | Avg total distance | Avg total time | Avg total reward | "
            "Collisions (episodes) | Success | Min distance |\n" + "|---" * 7 + "|"
        )
        for s, m in enumerate(run["per_seed"]):
            lines.append(
                f"| {s} | {m['total_distance']:.3f} | {m['total_time']:.2f} | "
                f"{m['total_reward']:.2f} | {m['collisions']:.0f} "
                f"({100 * m['collision_episodes']:.0f}%) | {100 * m['success']:.1f}% | "
                f"{m['min_distance']:.3f} |"
            )
    lines += notes
    lines.append("")
    lines.append(
        "The paper's Table III (its own world and reward; not comparable number for number):"
    )
    lines.append("")
    lines.append(
        "| Method | Avg total distance | Avg total time | Avg total reward | "
        "Collision numbers | Success rate |\n|---|---|---|---|---|---|"
    )
    for k, v in PAPER_TABLE_III.items():
        lines.append(f"| {LABELS[k].split(' (')[0]} (paper) | " + " | ".join(v) + " |")
    return "\n".join(lines)


def _scenes_md(res: dict[str, Any]) -> str:
    out = []
    scenes = {res["fig6"]["name"]: res["fig6"], **res["scenes"]}
    for name, sc in scenes.items():
        out.append(
            f"### Scene {name}: {sc['num_robots']} robots, arena half-size "
            f"{sc['arena_half_size']} m, {sc['steps']} steps\n\n"
            "| Method | Total distance (m) | Average time (steps) | Success (robots arrived) | "
            "Collisions (pair-steps) | Min distance (m) |\n|---|---|---|---|---|---|"
        )
        for method, m in sc["methods"].items():
            out.append(
                f"| {sc['labels'][method]} | {m['total_distance']:.3f} | {m['average_time']:.2f} | "
                f"{'yes' if m['success'] else 'no'} ({m['reached']}/{sc['num_robots']}) | "
                f"{m['collisions']:.0f} | {m['min_distance']:.3f} |"
            )
        out.append("")
    out.append(
        "Average time: steps to first arrival averaged over the robots (the episode length for a "
        "robot that never arrives). One deterministic episode per method (MASAC acts on the mean "
        "of its policy); the fixed scenes' coordinates are documented in envs/scenarios.py."
    )
    return "\n".join(out)


def _table5_md(res: dict[str, Any]) -> str:
    t5 = res["table5"]
    head = (
        "| Method | cost_comfort | cost_smooth | cost_energy | L_distance (m) | "
        "min distance (m) | QP converged | fallbacks | max violation |\n"
        "|---|---|---|---|---|---|---|---|---|"
    )
    out = []
    for part, title in (
        ("fixed", f"the {t5['fixed_scene']} scene"),
        ("random", f"{t5['random_scenes']} random scenes (means over robots and scenes)"),
    ):
        out.append(f"### Table V: back-ends on MASAC's front-end waypoints of {title}\n")
        out.append(head)
        for b, rows in t5["backends"].items():
            r = rows[part]
            out.append(
                f"| {BACKEND_LABELS[b]} | {r['cost_comfort']:.3e} | {r['cost_smooth']:.2f} | "
                f"{r['cost_energy']:.3f} | {r['path_length']:.3f} | {r['min_distance_smooth']:.3f}"
                f" | {100 * r['converged']:.0f}% | {r['fallbacks']}/{r['trajectories']} | "
                f"{r['max_violation']:.3f} |"
            )
        any_row = next(iter(t5["backends"].values()))[part]
        out.append(
            f"\nFront-end waypoints' own minimum distance: "
            f"{any_row['min_distance_waypoints']:.3f} m.\n"
        )
    out.append(
        f"Metrics per robot trajectory ({t5['episode_length']}-step front-end episodes, waypoints "
        "held at the goal once reached), sampled every r = 0.05 s (Table IV), means over robots; "
        "min distance: smallest pairwise distance of the smooth trajectories sampled every 0.01 "
        "s; fallbacks: QP results replaced by the closed-form minimal snap; max violation: of the "
        "safety-zone and dynamic bounds, relative to the bound.\n"
    )
    out.append("The paper's Table V (its discretization is not given):\n")
    out.append(
        "| Method | cost_comfort | cost_smooth | cost_energy | L_distance |\n" + "|---" * 5 + "|"
    )
    for b, v in PAPER_TABLE_V.items():
        out.append(
            f"| {BACKEND_LABELS[b]} (paper) | {v[0]:.3e} | {v[1]:.3f} | {v[2]:.3f} | {v[3]:.3f} |"
        )
    return "\n".join(out)


def tables_markdown(res: dict[str, Any]) -> str:
    s = res["settings"]
    parts = [
        "# Section IV reproduced: Table III, Fig. 6, Fig. 7, Table V",
        "",
        f"Generated by `{s['command']}` in {s['runtime_s']:.0f} s. MASAC front-end: "
        f"{s['policy_label'] or 'none'}.",
        "",
        _table3_md(res),
        "",
        "## Fig. 6 scene and the 6-/12-robot scenes (Fig. 7)",
        "",
        _scenes_md(res),
    ]
    if res.get("table5"):
        parts += ["", "## Table V", "", _table5_md(res)]
    else:
        parts += [
            "",
            "## Table V",
            "",
            "Not run: it smooths MASAC's front-end waypoints, and masac is not in --methods.",
        ]
    return "\n".join(parts) + "\n"


# --------------------------------------------------------------------------- figures
def _colors(n: int):
    import matplotlib.pyplot as plt

    return plt.cm.tab10(np.arange(n) % 10) if n <= 10 else plt.cm.tab20(np.arange(n) % 20)


def _draw_scene(ax, sc: dict[str, Any], method: str, safe: float, goal_radius: float) -> None:
    from matplotlib.patches import Circle, Rectangle

    m = sc["methods"][method]
    pos = m["pos"]  # [T+1, N, 2]
    goals = sc["goals"]
    h = sc["arena_half_size"]
    k = m["min_distance_step"]
    for i, c in enumerate(_colors(pos.shape[1])):
        end = min(m["first_reach_step"][i], pos.shape[0] - 1)
        ax.plot(pos[: end + 1, i, 0], pos[: end + 1, i, 1], "-", color=c, lw=1.6)
        ax.plot(pos[: end + 1 : 5, i, 0], pos[: end + 1 : 5, i, 1], ".", color=c, ms=4)
        ax.plot(*goals[i], "*", color=c, ms=13, mec="k", mew=0.6)
        ax.plot(*pos[0, i], "s", mfc="none", mec=c, ms=9, mew=1.8)  # hollow: goals may coincide
        ax.add_patch(Circle(goals[i], goal_radius, fill=False, ls=":", color=c, lw=0.8))
        ax.add_patch(Circle(pos[k, i], safe / 2, color=c, alpha=0.25, lw=0))
    ax.add_patch(Rectangle((-h, -h), 2 * h, 2 * h, fill=False, color="0.4", lw=1.0))
    ax.set(xlim=(-h - 0.05, h + 0.05), ylim=(-h - 0.05, h + 0.05), xlabel="x [m]", ylabel="y [m]")
    ax.set_aspect("equal")
    ax.grid(alpha=0.3)
    status = "success" if m["success"] else f"{m['reached']}/{pos.shape[1]} arrived"
    status += f", {m['collisions']:.0f} collision pair-steps"
    ax.set_title(
        f"{sc['labels'][method]}\nmin dist {m['min_distance']:.3f} m at step {k}\n{status}",
        fontsize=9,
    )


def _legend_handles(safe: float):
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    return [
        Line2D([], [], color="k", lw=1.6, marker=".", ms=4, label="path (dots every 5 steps)"),
        Line2D([], [], color="k", ls="", marker="s", mfc="none", ms=8, mew=1.5, label="start"),
        Line2D([], [], color="k", ls="", marker="*", ms=12, label="goal (dotted: goal radius)"),
        Patch(color="k", alpha=0.25, label=f"robot discs (diameter {safe} m), closest approach"),
        Patch(fill=False, edgecolor="0.4", label="arena walls"),
    ]


def fig6(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    sc = res["fig6"]
    safe = res["settings"]["safe_distance"]
    methods = list(sc["methods"])
    fig, axes = plt.subplots(1, len(methods) + 1, figsize=(4.3 * (len(methods) + 1), 5.4))
    for ax, method in zip(axes, methods, strict=False):
        _draw_scene(ax, sc, method, safe, res["settings"]["goal_radius"])
    fig.legend(handles=_legend_handles(safe), loc="lower center", ncol=5, fontsize=8)
    ax = axes[-1]
    vals = [sc["methods"][m]["min_distance"] for m in methods]
    x = np.arange(len(methods))
    bars = ax.bar(x, vals, color=[COLORS[m] for m in methods], label="this reproduction")
    ax.bar_label(bars, fmt="%.3f", fontsize=8)
    paper = [PAPER_FIG6_MIN_DISTANCE.get("orca" if m.startswith("orca") else m) for m in methods]
    px = [xi for xi, p in zip(x, paper, strict=True) if p is not None]
    ax.plot(px, [p for p in paper if p is not None], "kx", ms=9, mew=2, label="paper (Fig. 6)")
    ax.axhline(safe, color="r", ls="--", lw=1.2, label=f"safe_distance {safe} m")
    ax.set_xticks(x, [SHORT[m] for m in methods])
    ax.set(
        ylabel="minimum pairwise distance [m]",
        title=f"Minimum distance, {sc['name']} scene",
        ylim=(0, max(vals + [safe]) * 1.35),
    )
    ax.legend(fontsize=7, loc="upper left")
    ax.grid(alpha=0.3, axis="y")
    fig.suptitle(f"Fig. 6 style: the 3-robot {sc['name']} scene ({sc['steps']} steps)", fontsize=11)
    fig.tight_layout(rect=(0, 0.07, 1, 0.97))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def fig7(res: dict[str, Any], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    scenes = res["scenes"]
    safe = res["settings"]["safe_distance"]
    methods = list(next(iter(scenes.values()))["methods"])
    cols = len(methods) + 2
    fig, axes = plt.subplots(
        len(scenes), cols, figsize=(3.9 * cols, 5.0 * len(scenes)), squeeze=False
    )
    for row, (name, sc) in zip(axes, scenes.items(), strict=True):
        for ax, method in zip(row, methods, strict=False):
            _draw_scene(ax, sc, method, safe, res["settings"]["goal_radius"])
            ax.set_title(f"{name} ({sc['num_robots']} robots)\n" + ax.get_title(), fontsize=8)
        x = np.arange(len(methods))
        for ax, key, ylabel in (
            (row[-2], "total_distance", "total distance [m]"),
            (row[-1], "average_time", "average time [steps]"),
        ):
            vals = [sc["methods"][m][key] for m in methods]
            bars = ax.bar(x, vals, color=[COLORS[m] for m in methods])
            for b, m in zip(bars, methods, strict=True):
                if not sc["methods"][m]["success"]:
                    b.set_hatch("//")
            ax.bar_label(bars, fmt="%.2f", fontsize=8)
            ax.set_xticks(x, [SHORT[m] for m in methods])
            ax.set(
                ylabel=ylabel,
                title=f"{name}: {ylabel.split(' [')[0]}",
                ylim=(0, max(vals) * 1.25 if max(vals) > 0 else 1),
            )
            ax.grid(alpha=0.3, axis="y")
        row[-1].axhline(sc["steps"], color="gray", ls=":", lw=1)
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    extra = [
        Patch(facecolor="w", edgecolor="k", hatch="//", label="bar: not every robot arrived"),
        Line2D([], [], color="gray", ls=":", label="episode length (steps)"),
    ]
    fig.legend(handles=_legend_handles(safe) + extra, loc="lower center", ncol=7, fontsize=8)
    fig.suptitle(
        "Fig. 7 style: MASAC against perfect-sensing ORCA on the larger scenes", fontsize=11
    )
    fig.tight_layout(rect=(0, 0.045, 1, 0.98))
    fig.savefig(path, dpi=100)
    plt.close(fig)


# --------------------------------------------------------------------------- driver
def _jsonable(x: Any) -> Any:
    if isinstance(x, dict):
        return {str(k): _jsonable(v) for k, v in x.items() if k != "pos"}
    if isinstance(x, list | tuple):
        return [_jsonable(v) for v in x]
    if isinstance(x, np.ndarray):
        return _jsonable(x.tolist())
    if isinstance(x, np.generic):
        x = x.item()
    if isinstance(x, float) and not math.isfinite(x):
        return None
    return x


def run(
    out: Path = Path("out/eval"),
    runs: Path | None = None,
    policy_dir: Path | None = None,
    episodes: int = 100,
    methods: tuple[str, ...] = METHODS + BASELINES_TODO,
    scenes: tuple[str, ...] = DEFAULT_SCENES,
    fig6_scene: str = "crossing",
    backends: tuple[str, ...] | None = None,
    table5_scenes: int | None = None,
    scene_steps: int = 100,
    command: str = "python -m experiments.evaluate",
    progress: bool = True,
) -> dict[str, Any]:
    """Everything in the module docstring; returns the ``results.json`` contents.

    Raises ``ValueError`` for unknown method, scene or back-end names (listing the valid ones)
    and ``FileNotFoundError`` for a run directory without checkpoints or a missing policy.
    """
    import qp

    t_start = time.perf_counter()
    methods = validate_names("method", list(methods), METHODS + BASELINES_TODO)
    scenes = validate_names("scenario", list(scenes), FIXED_SCENES)
    validate_names("scenario", [fig6_scene], FIXED_SCENES)
    backends = validate_names("back-end", list(backends or qp.METHODS), qp.METHODS)
    for name, v in (("episodes", episodes), ("scene_steps", scene_steps)):
        if not isinstance(v, int) or v < 1:
            raise ValueError(f"{name} must be an int >= 1, got {v!r}")
    table5_scenes = episodes if table5_scenes is None else table5_scenes
    if not isinstance(table5_scenes, int) or table5_scenes < 1:
        raise ValueError(f"table5_scenes must be an int >= 1, got {table5_scenes!r}")
    seeds = _check_run_dir(Path(runs)) if runs is not None else 0  # fail fast, before any work

    import jax

    from envs import EnvParams
    from masac_jax.evaluate import EVAL_SEED, eval_scenes
    from masac_jax.orca import WORLD_TUNED, world_config

    def say(msg: str) -> None:
        if progress:
            print(f"[{time.perf_counter() - t_start:6.1f} s] {msg}", flush=True)

    implemented = [m for m in methods if m in METHODS]
    policy, policy_label = None, None
    if "masac" in implemented:
        policy, policy_label = _load_frontend(policy_dir, Path(runs) if runs else None)
    params = policy.env_params(3) if policy is not None else EnvParams(num_robots=3)
    labels = {m: LABELS[m] for m in methods}
    if policy is not None:
        labels["masac"] = policy_label

    say(f"Table III: {implemented} on {episodes} random scenes")
    t3 = _eval_table3(implemented, params, policy, episodes)
    starts, goals = eval_scenes(params, episodes)
    ref = straight_line_reference(starts, goals, params)
    t_len = int(params.episode_length)
    reference = {
        "total_time": float(np.minimum(ref["steps"], t_len).sum(-1).mean()),
        "total_time_uncapped": float(ref["steps"].sum(-1).mean()),
        "axis_bound_time": float(np.minimum(ref["axis_bound"], t_len).sum(-1).mean()),
        "total_distance": float(ref["distance"].sum(-1).mean()),
        "feasible": float((ref["steps"] <= t_len).all(-1).mean()),
    }
    rows = {}
    for m in methods:
        if m in METHODS:
            rows[m] = {"label": labels[m], "metrics": t3[m]}
        else:
            rows[m] = {"label": labels[m], "not_implemented": True, "metrics": None}
    table3 = {"rows": rows, "reference": reference}
    if runs is not None:
        say(f"Table III: {seeds} seed(s) of {runs}")
        table3["run"] = _eval_run(Path(runs), seeds, params, episodes)

    scene_res = {}
    for name in (fig6_scene, *scenes):
        if name in scene_res:
            continue
        say(f"scene {name}: {implemented}")
        sc = _eval_scene(name, implemented, scene_steps, policy)
        sc["name"] = name
        sc["labels"] = {m: labels[m] for m in implemented}
        scene_res[name] = sc

    table5 = None
    if policy is not None:
        say(f"Table V: {backends} on {fig6_scene} + {table5_scenes} random scenes")
        table5 = _table5(policy, backends, table5_scenes, fig6_scene)

    orca_cfg = world_config(params)
    res = {
        "settings": {
            "command": command,
            "episodes": episodes,
            "eval_seed": EVAL_SEED,
            "episode_length": t_len,
            "scene_steps": scene_steps,
            "dt": float(params.dt),
            "safe_distance": float(params.safe_distance),
            "goal_radius": float(params.goal_radius),
            "orca_speed": float(orca_cfg.max_speed),
            "world_tuned": dict(WORLD_TUNED),
            "policy_label": policy_label,
            "policy_info": policy.info if policy is not None else None,
            "policy_obs_params": policy.obs_params if policy is not None else None,
            "methods": methods,
            "backends": backends if table5 else [],
            "jax": jax.__version__,
        },
        "table3": table3,
        "fig6": scene_res[fig6_scene],
        "scenes": {k: scene_res[k] for k in scenes},
        "table5": table5,
    }
    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    say("figures")
    fig6(res, out / "fig6_crossing.png")
    fig7(res, out / "fig7_generalization.png")
    res["settings"]["runtime_s"] = time.perf_counter() - t_start
    (out / "tables.md").write_text(tables_markdown(res))
    (out / "results.json").write_text(json.dumps(_jsonable(res), indent=2))
    say(f"wrote {out / 'tables.md'}, results.json, fig6_crossing.png, fig7_generalization.png")
    return res


def _parser() -> argparse.ArgumentParser:
    ap = argparse.ArgumentParser(
        prog="python -m experiments.evaluate",
        description=__doc__.split("\n\n")[0],
        formatter_class=argparse.RawDescriptionHelpFormatter,
    )
    ap.add_argument("--out", type=Path, default=Path("out/eval"), help="output directory")
    ap.add_argument(
        "--runs",
        type=Path,
        default=None,
        help="a multi-seed training run directory: every seed gets evaluated",
    )
    ap.add_argument(
        "--policy-dir",
        type=Path,
        default=None,
        help="a Policy.save() directory used as the MASAC front-end (default: the shipped policy)",
    )
    ap.add_argument(
        "--episodes",
        type=int,
        default=None,
        help="random scenes of Table III (default 100; --quick: 8)",
    )
    ap.add_argument(
        "--methods",
        default=",".join(METHODS + BASELINES_TODO),
        help=f"comma-separated, of {list(METHODS + BASELINES_TODO)} (the last three: empty rows)",
    )
    ap.add_argument(
        "--scenes",
        default=",".join(DEFAULT_SCENES),
        help=f"comma-separated fixed scenes for Fig. 7, of {list(FIXED_SCENES)}",
    )
    ap.add_argument("--fig6-scene", default="crossing", help="the scene of Fig. 6")
    ap.add_argument(
        "--backends",
        default=None,
        help="comma-separated back-ends of Table V (default: all of qp.METHODS)",
    )
    ap.add_argument(
        "--table5-scenes",
        type=int,
        default=None,
        help="random scenes of Table V (default: --episodes; --quick: 3)",
    )
    ap.add_argument(
        "--scene-steps",
        type=int,
        default=None,
        help="episode length on the fixed scenes (default 100; --quick: 60)",
    )
    ap.add_argument(
        "--quick", action="store_true", help=f"small fast run: {QUICK} unless given explicitly"
    )
    ap.add_argument("--no-progress", action="store_true")
    return ap


def main(argv: list[str] | None = None) -> dict[str, Any]:
    argv = sys.argv[1:] if argv is None else list(argv)
    a = _parser().parse_args(argv)

    def pick(value, key, full):
        return value if value is not None else (QUICK[key] if a.quick else full)

    episodes = pick(a.episodes, "episodes", 100)
    return run(
        out=a.out,
        runs=a.runs,
        policy_dir=a.policy_dir,
        episodes=episodes,
        methods=tuple(_split(a.methods)),
        scenes=tuple(_split(a.scenes)),
        fig6_scene=a.fig6_scene,
        backends=tuple(_split(a.backends)) if a.backends else None,
        table5_scenes=pick(a.table5_scenes, "table5_scenes", episodes),
        scene_steps=pick(a.scene_steps, "scene_steps", 100),
        command=" ".join(["python -m experiments.evaluate", *argv]),
        progress=not a.no_progress,
    )


def cli(argv: list[str] | None = None) -> None:
    """``main`` for the command line: bad input exits with a one-line message, no traceback."""
    try:
        main(argv)
    except (ValueError, FileNotFoundError) as err:
        raise SystemExit(f"error: {err}") from None


if __name__ == "__main__":
    cli()
