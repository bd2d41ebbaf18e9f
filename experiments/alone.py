"""How much of the front-end's failure is the interaction: Table III's random scenes of each team
size, driven by the policy with its team and by the same policy with each robot alone.

    python -m experiments.alone --out docs/results/evaluate/alone.json

For every test scene of ``--team-sizes`` (the scenes, worlds and rollout keys of
``experiments.evaluate``'s Table III), each robot also drives from its own start to its own goal
with its teammates removed (a team of one in the same arena, the same episode length and the same
deterministic policy). A scene succeeds alone when every robot arrives alone; the straight-line
reference (``experiments.reference``) says when every robot could. The team's failed scenes that
also fail alone are lost to the policy's own driving; the others to the interaction.
"""

from __future__ import annotations

import json
import time
from typing import Any

import jax
import numpy as np

from experiments._cli import command, command_line, parser, write_json
from experiments.cases import Case, make_case, scene_batch
from experiments.evaluate import DEFAULT_TEAM_SIZES
from experiments.reference import straight_line_reference

__all__ = ["SLACK_BINS", "alone_case", "main"]

SLACK_BINS = (0.0, 0.8, 0.86, 0.92, 1.0)
"""Edges of the bins of a scene's slowest straight line as a fraction of the episode length
(40, 43, 46 and 50 steps of the 3-robot world's 50); the last bin holds the scenes whose
slowest straight line takes more than the episode too."""


def alone_case(frontend: Any, case: Case, detail: bool = False) -> dict[str, Any]:
    """``case`` (random scenes) driven by ``frontend`` with the team and with each robot alone:
    the share of scenes where every robot arrives in each, where the straight line lets every
    robot arrive (and the median over scenes of the slowest robot's straight-line steps), the
    team's failed scenes and how many of them also fail alone, the mean
    steps a robot alone takes above its straight line (robots that arrive), and both successes in
    each bin of ``SLACK_BINS`` (``by_slack``: the scenes by how much of the episode their slowest
    robot's straight line takes). ``detail`` adds each
    robot's first step within its goal alone (``alone_steps`` ``[E][N]``, ``T + 1``: never)."""
    from experiments.evaluation import (
        Method,
        _episodes_fn,
        _first_arrival,
        _rollout_keys,
        observed_world,
        run_episodes,
    )
    from masac_jax.frontends import as_controller

    team_ok = run_episodes(Method("team", "", frontend), case).metrics["success"].astype(bool)
    starts, goals = scene_batch(case)
    e, n = starts.shape[:2]
    params = observed_world(frontend, case.params)
    t = int(params.episode_length)
    one = params.replace(num_robots=1)
    solo = jax.jit(_episodes_fn(as_controller(frontend, one), one))
    r, _ = solo(starts.reshape(e * n, 1, 2), goals.reshape(e * n, 1, 2), _rollout_keys(e * n))
    steps = _first_arrival(np.asarray(r.reached), never=t + 1).reshape(e, n)
    arrived = steps <= t
    alone_ok = arrived.all(axis=-1)
    line = straight_line_reference(starts, goals, params)["steps"]  # [E, N]
    out = {
        **case.describe(),
        "team_success": float(team_ok.mean()),
        "alone_success": float(alone_ok.mean()),
        "straight_line_feasible": float((line <= t).all(axis=-1).mean()),
        "straight_line_slowest_median": float(np.median(line.max(axis=-1))),
        "team_failed": int((~team_ok).sum()),
        "team_failed_alone_too": int((~team_ok & ~alone_ok).sum()),
        "alone_steps_over_line": float((steps - line)[arrived].mean()) if arrived.any() else None,
    }
    frac = line.max(axis=-1) / t
    out["by_slack"] = []
    for i, (lo, hi) in enumerate(zip(SLACK_BINS[:-1], SLACK_BINS[1:], strict=True)):
        last = i == len(SLACK_BINS) - 2
        sel = (frac >= lo) & ((frac < hi) | last)
        out["by_slack"].append(
            {
                "from": lo,
                "to": None if last else hi,
                "scenes": int(sel.sum()),
                "team_success": float(team_ok[sel].mean()) if sel.any() else None,
                "alone_success": float(alone_ok[sel].mean()) if sel.any() else None,
            }
        )
    if detail:
        out["alone_steps"] = steps.tolist()
    return out


def _parser():
    ap = parser("alone", __doc__)
    ap.add_argument("--team-sizes", type=int, nargs="+", default=list(DEFAULT_TEAM_SIZES))
    ap.add_argument("--episodes", type=int, default=500, help="scenes per team size (Table III's)")
    ap.add_argument(
        "--policy-dir", default=None, help="a Policy.save directory (default: the shipped policy)"
    )
    ap.add_argument("--out", default=None, help="write the results as JSON here")
    return ap


def main(argv: list[str] | None = None) -> dict[str, Any]:
    args = _parser().parse_args(argv)
    if args.episodes < 1 or any(n < 1 for n in args.team_sizes):
        raise ValueError(
            f"--episodes and --team-sizes must be >= 1, got {args.episodes} and {args.team_sizes}"
        )
    from masac_jax.frontends import load_frontend

    t0 = time.perf_counter()
    policy, label = load_frontend("pretrained" if args.policy_dir is None else args.policy_dir)
    base = policy.env_params(1)
    cases = []
    for n in args.team_sizes:
        cases.append(alone_case(policy, make_case("random", base, n, episodes=args.episodes)))
        print(json.dumps(cases[-1]), flush=True)
    res = {
        "command": command_line("alone", argv),
        "policy": label,
        "seconds": round(time.perf_counter() - t0),
        "cases": cases,
    }
    if args.out:
        write_json(args.out, res)
    return res


cli = command(main)

if __name__ == "__main__":
    cli()
