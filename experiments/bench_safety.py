"""The decentralized safety filter (``masac_jax.safety``) on held-out scenes: each policy with and
without the filter, per evaluation case.

Policies: ``shipped``, the shipped MASAC policy (``load_pretrained()``: the paper's observation
layout, unlimited sensing, k = 2); ``goal``, straight to the goal at 0.5 m/s with no avoidance,
and ``scripted``, ``ScriptedPolicy`` (goal seeking with repulsion), both in the default relative
layout (sensing radius 1 m, k = 4); ``random``, an untrained actor
(``tests/policies.py::random_policy``, the default layout).
Each row rolls the policy out with ``masac_jax.evaluate.evaluate_case`` on the case's ``split``
scenes (``test`` by default; ``val`` for choosing the filter's options), raw (filter ``none``) or
through ``SafetyFilter`` with each method. Columns: success (every robot reached its goal; with
its binomial standard error), episodes with any collision, collision pair-steps (summed over the
episodes), mean total time (the sum over robots of the steps to the first arrival, the episode
length if never), the smallest pairwise distance, and the run time of the compiled evaluation
(compilation excluded).

    python -m experiments.bench_safety                      # 100 test scenes per case
    python -m experiments.bench_safety --quick              # goal seeker, 2 cases, 20 scenes
    python -m experiments.bench_safety --split val --num 50 --methods orca --margin 0.05
"""

from __future__ import annotations

import json
import math
import time
from collections.abc import Callable
from pathlib import Path
from typing import Any

import jax
import jax.numpy as jnp

from envs import EnvParams, obs_layout
from experiments._cli import command, parser, split_names, validate_names
from masac_jax.evaluate import CASES, evaluate_case
from masac_jax.safety import METHODS, SafetyFilter, SafetyOptions

__all__ = ["DEFAULT_CASES", "POLICIES", "bench", "main"]

POLICIES = ("shipped", "goal", "scripted", "random")
DEFAULT_POLICIES = ("shipped", "goal", "scripted")
DEFAULT_CASES = ("random3", "random6", "random12", "one_sided6", "bilateral12")
QUICK = {"policies": "goal", "cases": "random3,crossing", "num": 20}
"""``--quick``: the settings it replaces."""


def _goal_seeker(params: EnvParams, speed: float = 0.5) -> Callable[[jax.Array], jax.Array]:
    """Actions ``[..., N, 2]`` towards each robot's goal at ``speed`` (no avoidance)."""
    lay = obs_layout(params)

    def act(obs: jax.Array) -> jax.Array:
        g = obs[..., lay["goal_rel"]]
        v = speed * g / jnp.maximum(jnp.linalg.norm(g, axis=-1, keepdims=True), 1e-6)
        a = (v - (1.0 - params.damping) * obs[..., lay["vel"]]) / (params.dt * params.max_accel)
        return jnp.clip(a, -1.0, 1.0)

    return act


def _policy(name: str) -> tuple[Any, EnvParams]:
    """The policy (``act(obs)`` or a callable on observations) and the world it acts in."""
    if name == "shipped":
        from masac_jax.policy import load_pretrained

        policy = load_pretrained()
        return policy, policy.env_params(3)
    if name == "goal":
        return _goal_seeker(EnvParams()), EnvParams()
    if name == "scripted":
        from masac_jax.baselines.scripted import ScriptedPolicy

        return ScriptedPolicy(EnvParams()), EnvParams()
    from tests.policies import random_policy

    policy = random_policy()
    return policy, policy.env_params(3)


def bench(
    policy_name: str,
    case: str,
    method: str,
    options: SafetyOptions,
    num: int,
    split: str,
) -> dict[str, float]:
    """One row: ``evaluate_case`` summary of the policy, raw (``method="none"``) or filtered."""
    policy, base = _policy(policy_name)
    if method == "none":
        act = getattr(policy, "act", policy)
        controller = lambda key, obs, state: act(obs)  # noqa: E731
    else:
        opts = SafetyOptions(**{**vars(options), "method": method})
        controller = SafetyFilter(policy, base, opts).controller
    program = jax.jit(lambda: evaluate_case(controller, case, base, num, split))
    compiled = program.lower().compile()
    t0 = time.perf_counter()
    out = jax.block_until_ready(compiled())
    seconds = time.perf_counter() - t0
    row = {k: float(v) for k, v in out.items()}
    row["run_seconds"] = seconds
    return row


def _fmt(policy: str, case: str, method: str, r: dict[str, float], num: int) -> str:
    p = r["success"]
    se = math.sqrt(p * (1 - p) / num)
    cells = [
        policy,
        case,
        method,
        f"{100 * p:.1f} ± {100 * se:.1f}",
        f"{100 * r['collision_episode']:.1f}",
        f"{r['collisions']:.0f}",
        f"{r['total_time']:.2f}",
        f"{r['min_distance']:.3f}",
        f"{r['run_seconds']:.2f}",
    ]
    return "| " + " | ".join(cells) + " |"


def _parser():
    ap = parser("bench_safety", __doc__)
    ap.add_argument("--policies", default=",".join(DEFAULT_POLICIES), help=f"of {list(POLICIES)}")
    ap.add_argument("--cases", default=",".join(DEFAULT_CASES), help="names of evaluate.CASES")
    ap.add_argument(
        "--methods",
        default=",".join(METHODS),
        help=f"filter methods besides the raw policy, of {list(METHODS)}",
    )
    ap.add_argument("--num", type=int, default=100, help="scenes per case (default 100)")
    ap.add_argument("--split", choices=("test", "val"), default="test")
    defaults = SafetyOptions()
    ap.add_argument("--margin", type=float, default=defaults.margin)
    ap.add_argument("--time-horizon", type=float, default=defaults.time_horizon)
    ap.add_argument("--cbf-rate", type=float, default=defaults.cbf_rate)
    ap.add_argument("--json", type=Path, default=None, help="also write the rows to this file")
    ap.add_argument(
        "--quick",
        action="store_true",
        help="the goal seeker on random3 and crossing, 20 scenes each (overrides "
        "--policies, --cases, --num)",
    )
    return ap


def main(argv: list[str] | None = None) -> list[dict[str, Any]]:
    args = _parser().parse_args(argv)
    if args.quick:
        for name, value in QUICK.items():
            setattr(args, name, value)
    policies = validate_names("policies", split_names(args.policies), POLICIES)
    cases = validate_names("cases", split_names(args.cases), list(CASES))
    methods = validate_names("methods", split_names(args.methods), METHODS)
    if args.num < 1:
        raise ValueError(f"--num must be >= 1, got {args.num}")
    options = SafetyOptions(
        margin=args.margin, time_horizon=args.time_horizon, cbf_rate=args.cbf_rate
    )
    print(
        f"safety filter: {options}; {args.num} {args.split} scenes per case; "
        f"device {jax.devices()[0].platform}"
    )
    header = (
        "| Policy | Case | Filter | Success (%) | Collision episodes (%) | Collision pair-steps "
        "| Total time (steps) | Min distance (m) | Run (s) |"
    )
    print(header)
    print("|---|---|---|---:|---:|---:|---:|---:|---:|")
    rows = []
    for policy in policies:
        for case in cases:
            for method in ("none", *methods):
                r = bench(policy, case, method, options, args.num, args.split)
                print(_fmt(policy, case, method, r, args.num), flush=True)
                rows.append({"policy": policy, "case": case, "filter": method, **r})
    if args.json is not None:
        meta = {"options": vars(options), "num": args.num, "split": args.split}
        args.json.write_text(json.dumps({"meta": meta, "rows": rows}, indent=2))
    return rows


cli = command(main)

if __name__ == "__main__":
    cli()
