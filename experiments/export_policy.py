"""Exports one seed's actor from a training run as a small, self-contained policy directory.

    python -m experiments.export_policy RUN_DIR --out DIR [--seed S] [--step CHUNK]

Writes ``actor_params.npz``, ``policy.json`` and ``eval.json``: the deterministic policy's Table III
metrics on the 100 held-out random 3-robot scenes and on the one_sided(6) and bilateral(12) scenes.
``--out`` is required, so the shipped policy (``masac_jax/pretrained``) is replaced only when
asked for by name. The shipped policy was produced by ``python -m experiments.train --preset cpu
--seeds 1 --out runs/cpu --eval-every-chunks 4`` followed by ``python -m
experiments.export_policy runs/cpu --step 96 --out masac_jax/pretrained``.
"""

from __future__ import annotations

import json
from pathlib import Path

import jax

from envs import scenarios
from experiments._cli import command, parser
from masac_jax.evaluate import evaluate
from masac_jax.policy import Policy, load_policy


def policy_report(policy: Policy, episodes: int = 100) -> dict:
    """Table III metrics of ``policy`` on the held-out random scenes and the scaled scenes."""
    out = {}
    for name, num in (("random", episodes), ("crossing", 1), ("one_sided", 1), ("bilateral", 1)):
        n, h = scenarios.scenario_arena(name)
        params = policy.env_params(n, arena_half_size=h)
        m = jax.jit(
            lambda p=params, name=name, num=num: evaluate(policy.controller, p, num, name)
        )()
        out[name] = {k: float(v) for k, v in m.items()}
        out[name]["episodes"] = num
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
