"""Exports one seed's actor from a training run as a small, self-contained policy directory.

    python -m experiments.export_policy RUN_DIR --out DIR [--seed S] [--step CHUNK]

Writes ``actor_params.npz``, ``policy.json`` and ``eval.json``: the deterministic policy's Table III
metrics on 100 test scenes of each of ``REPORT_CASES`` (random scenes of 3, 6 and 12 robots and
the jittered fixed scenes).
``--out`` is required, so the shipped policy (``masac_jax/pretrained``) is replaced only when
asked for by name. The shipped policy was produced by ``python -m experiments.train --preset cpu
--seeds 1 --out runs/cpu --eval-every-chunks 4`` followed by ``python -m
experiments.export_policy runs/cpu --step 96 --out masac_jax/pretrained``.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax

from experiments._cli import command, parser
from masac_jax.evaluate import CASES, evaluate_case
from masac_jax.policy import Policy, load_policy

REPORT_CASES = ("random3", "random6", "random12", "crossing", "one_sided6", "bilateral12")
"""The cases of ``eval.json`` (``masac_jax.evaluate.CASES``)."""


def policy_report(policy: Policy, episodes: int = 100, split: str = "test") -> dict:
    """Table III metrics of ``policy`` on ``episodes`` scenes of each of ``REPORT_CASES``."""
    out = {}
    for name in REPORT_CASES:
        case = CASES[name]
        base = policy.env_params(case.num_robots)
        m = jax.jit(
            lambda c=name, b=base: evaluate_case(policy.controller, c, b, episodes, split)
        )()
        out[name] = {k: float(v) for k, v in m.items()}
        out[name].update(episodes=episodes, split=split)
    return out


def _parser():
    ap = parser("export_policy", __doc__)
    ap.add_argument("run_dir", type=Path, help="a training run directory")
    ap.add_argument("--seed", type=int, default=None, help="default: the best seed of eval.json")
    ap.add_argument("--step", type=int, default=None, help="checkpoint (chunk); default: latest")
    ap.add_argument(
        "--out", type=Path, required=True, help="the policy directory to write (required)"
    )
    return ap


def main(argv: list[str] | None = None) -> dict:
    args = _parser().parse_args(argv)
    policy = load_policy(args.run_dir, args.seed, args.step)
    report = policy_report(policy)
    policy.save(args.out)
    run_cfg = json.loads((args.run_dir / "config.json").read_text())["config"]
    (args.out / "eval.json").write_text(
        json.dumps(
            {
                "source": {**policy.info, "run_dir": args.run_dir.name},
                "train_config": run_cfg,
                "metrics": report,
            },
            indent=2,
        )
    )
    r = report["random"]
    print(
        f"exported {args.run_dir} seed {policy.info['seed']} (chunk {policy.info['chunk']}) to "
        f"{args.out}: random success {r['success']:.2f}, collision episodes "
        f"{r['collision_episode']:.2f}"
    )
    return report


cli = command(main)


if __name__ == "__main__":
    cli()
