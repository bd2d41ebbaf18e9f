# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.8
#   kernelspec:
#     display_name: Python 3 (ipykernel)
#     language: python
#     name: python3
# ---

# %% [markdown]
# # Initial temperature ablation (the paper's Fig. 5)
#
# MASAC learns one entropy temperature per robot (Eq. (14)). The paper reports that the
# initial value of each alpha_i changes the training speed: 0.01 converges fastest but
# degrades slightly at the end, larger initial values do not (Section IV-A, Fig. 5).
#
# The runs are one training program: `python -m experiments.train --alpha-inits ...` puts
# every initial temperature times every seed on the vmapped axis of one jitted program and
# trains it in resumable chunks (`--resume` continues a stopped run bit for bit). This notebook
# reads that run's files (`config.json`, `metrics.csv`, `eval.csv`) and plots
#
# - (a) each robot slot's alpha over training, averaged over the seeds of each initial value;
# - (b) the training reward curves (mean episode team return) with their min-max spread;
# - (c) the validation success (the run's held-out validation scenes, `eval_cases` of the
#   config, evaluated at every checkpoint) with its min-max spread over seeds;
#
# and tabulates the best and the final validation success per initial alpha, then evaluates
# every member on test scenes (disjoint from the validation ones) at the checkpoint chosen on
# validation. The budget is the `cpu` preset's before `margin_progress=1` and its 12 slots:
# 300k world-steps per run, 8 runs in one program.
#
# Parameters (papermill convention, next cell): `run_dir` is the run to read. The committed
# outputs come from
#
#     python -m experiments.train --preset cpu --gamma 0.95 --no-collision-terminal \
#         --env.margin-progress 0 --env.num-robots 6 --eval-cases random3 random6 --seeds 2 \
#         --alpha-inits 0.01 0.05 0.1 0.2 \
#         --total-env-steps 300000 --eval-episodes 100 --out runs/alpha_ablation
#     jupyter execute --inplace experiments/alpha_ablation.ipynb
#
# With `MASAC_ABLATION_BUDGET=tiny` the notebook first trains a seconds-long run through the
# same command into `MASAC_ABLATION_OUT/run` (default: a temporary directory), then reads it and
# writes its outputs there (the test suite's smoke run).
# `jupytext --sync experiments/alpha_ablation.ipynb` keeps the paired `.py` in step.

# %%
import json
import os
import tempfile
from pathlib import Path

import matplotlib.pyplot as plt
import numpy as np

import masac_jax
from experiments.logs import read_rows

# %% tags=["parameters"]
run_dir = os.environ.get("MASAC_ABLATION_RUN", "runs/alpha_ablation")
budget = os.environ.get("MASAC_ABLATION_BUDGET", "real")

# %%
repo = Path(masac_jax.__file__).resolve().parents[1]
if budget == "tiny":  # seconds: exercises every cell, learns nothing
    from experiments import train

    run_dir = Path(os.environ.get("MASAC_ABLATION_OUT") or tempfile.mkdtemp()) / "run"
    train.main(
        [
            "--seeds", "2", "--alpha-inits", "0.01", "0.2", "--out", str(run_dir),
            "--no-progress", "--num-envs", "4", "--total-env-steps", "224",
            "--warmup-env-steps", "64", "--iters-per-chunk", "10", "--buffer-size", "512",
            "--batch-size", "32", "--actor-hidden", "16", "--critic-hidden", "16",
            "--eval-episodes", "4", "--eval-every-chunks", "2", "--eval-cases", "random3",
            "--env.episode-length", "10",
        ]
    )  # fmt: skip
elif budget != "real":
    raise ValueError(f"MASAC_ABLATION_BUDGET must be 'real' or 'tiny', got {budget!r}")
run_dir = Path(run_dir)
if not run_dir.is_absolute():
    run_dir = repo / run_dir
meta = json.loads((run_dir / "config.json").read_text())
alphas, seeds = meta["alpha_inits"], meta["seeds"]
if not alphas:
    raise ValueError(f"{run_dir} was not trained with --alpha-inits")
config = meta["config"]


def curves(rows: list[dict[str, str]], key: str) -> tuple[np.ndarray, np.ndarray]:
    """``(env steps [C], values [A, S, C])`` of a per-chunk, per-member column."""
    members = len(alphas) * seeds
    by_member = [[r for r in rows if int(r["seed"]) == m] for m in range(members)]
    c = min(len(b) for b in by_member)
    steps = np.array([float(r["env_steps"]) for r in by_member[0][:c]])
    vals = np.array([[float(r[key]) for r in b[:c]] for b in by_member])
    return steps, vals.reshape(len(alphas), seeds, c)


metrics, evals = read_rows(run_dir / "metrics.csv"), read_rows(run_dir / "eval.csv")
slots = sorted(int(k[6:]) for k in metrics[0] if k.startswith("alpha_") and k[6:].isdigit())
steps, ret = curves(metrics, "return")
members = len(alphas) * seeds
chunk_steps = config["iters_per_chunk"] * config["num_envs"] * config["steps_per_iter"] * members
train_minutes = sum(chunk_steps / float(r["steps_per_s"]) for r in metrics if r["seed"] == "0") / 60
alpha_curve = np.stack([curves(metrics, f"alpha_{i}")[1] for i in slots], -1)  # [A, S, C, N]
eval_steps, val_success = curves(evals, "success")  # mean over the validation cases
_, val_collisions = curves(evals, "collision_episode")
print(
    f"{run_dir.name}: {len(alphas)} initial alphas x {seeds} seeds in one program, "
    f"{int(steps[-1]):,} env steps per run, validation cases {config['eval_cases']} "
    f"({config['eval_episodes']} scenes each), {len(slots)} robot slots; "
    f"{train_minutes:.1f} minutes of training chunks"
)

# %% [markdown]
# ## Fig. 5: (a) the temperatures, (b) the reward curves, (c) validation success

# %%
colors = plt.cm.viridis(np.linspace(0.0, 0.85, len(alphas)))
fig, (ax_a, ax_b, ax_c) = plt.subplots(1, 3, figsize=(16, 4.6))
for a, (alpha0, c) in enumerate(zip(alphas, colors, strict=True)):
    for i in range(len(slots)):
        ax_a.plot(
            steps,
            alpha_curve[a, :, :, i].mean(0),
            color=c,
            lw=1.0,
            alpha=0.8,
            label=f"alpha_init {alpha0}" if i == 0 else None,
        )
    for ax, x, curve in ((ax_b, steps, ret[a]), (ax_c, eval_steps, val_success[a])):
        ax.plot(x, curve.mean(0), color=c, lw=1.8, label=f"alpha_init {alpha0}")
        ax.fill_between(x, curve.min(0), curve.max(0), color=c, alpha=0.2, lw=0)
ax_a.set(
    xlabel="env steps per run",
    ylabel="temperature alpha_i (mean over seeds)",
    yscale="log",
    title="(a) self-tuned temperature of each robot slot",
)
ax_b.set(
    xlabel="env steps per run",
    ylabel="mean episode team return (training)",
    title=f"(b) reward curves, mean and min-max over {seeds} seeds",
)
ax_c.set(
    xlabel="env steps per run",
    ylabel="validation success",
    title=f"(c) validation success, mean and min-max over {seeds} seeds",
    ylim=(-0.02, 1.02),
)
for ax in (ax_a, ax_b, ax_c):
    ax.grid(alpha=0.3)
    ax.legend(fontsize=8)
fig.suptitle(f"Initial temperature ablation: {seeds} seeds x {int(steps[-1]):,} env steps per run")
fig.tight_layout()
out = run_dir if budget == "tiny" else repo / "docs" / "results" / "alpha_ablation"
out.mkdir(parents=True, exist_ok=True)
fig.savefig(out / "alpha_ablation.png", dpi=120)
plt.show()

# %% [markdown]
# ## Validation success per initial alpha
#
# Mean and standard deviation over the seeds of the best checkpoint's and the final
# checkpoint's validation success (mean over the config's validation cases), the final share of
# episodes with a collision, and the final temperature.

# %%
lines = [
    "| alpha_init | best validation success | final validation success | final collision "
    "episodes | final alpha (mean over slots, seeds) |",
    "|---:|---:|---:|---:|---:|",
]
for a, alpha0 in enumerate(alphas):
    best, final = val_success[a].max(-1), val_success[a][:, -1]
    lines.append(
        f"| {alpha0} | {best.mean():.3f} ± {best.std():.3f} | {final.mean():.3f} ± "
        f"{final.std():.3f} | {val_collisions[a][:, -1].mean():.3f} | "
        f"{alpha_curve[a, :, -1].mean():.4f} |"
    )
table = "\n".join(lines)
print(table)
summary = {
    "budget": budget,
    "run_dir": run_dir.name,
    "alphas": list(map(float, alphas)),
    "seeds": seeds,
    "env_steps": float(steps[-1]),
    "train_minutes": train_minutes,
    "eval_cases": config["eval_cases"],
    "eval_episodes": config["eval_episodes"],
    "best_validation_success": val_success.max(-1).tolist(),
    "final_validation_success": val_success[..., -1].tolist(),
    "final_collision_episodes": val_collisions[..., -1].tolist(),
    "final_alpha": alpha_curve[:, :, -1].mean(-1).tolist(),
}

# %% [markdown]
# ## Test scenes, at the checkpoint chosen on validation
#
# The validation curves above pick the checkpoint (the kept one with the best mean validation
# score over every member, `export_policy.select_on_validation`: one training budget for every
# initial alpha); every member is then evaluated there on test scenes from `EVAL_SEED`, disjoint
# from the validation scenes, with the evaluation's cases (random scenes, 3 robots in 50 steps
# and 6 in 100, Table III's metrics). Mean and standard deviation over the seeds of each
# initial alpha.

# %%
from envs import EnvParams  # noqa: E402
from experiments.cases import make_case  # noqa: E402
from experiments.evaluation import evaluate_seeds  # noqa: E402

test_episodes = 8 if budget == "tiny" else 500
cases = [make_case("random", EnvParams(), n, episodes=test_episodes) for n in (3, 6)]
test = evaluate_seeds(run_dir, members, cases)
chunk = test["chunk"]  # checkpoints count chunks from 1, eval.csv from 0
chosen_steps = next(float(r["env_steps"]) for r in evals if int(r["chunk"]) == chunk - 1)
test_lines = [
    "| alpha_init | "
    + " | ".join(f"test success, {c.num_robots} robots" for c in cases)
    + " | "
    + " | ".join(f"collision episodes, {c.num_robots} robots" for c in cases)
    + " |",
    "|---:|" + "---:|" * (2 * len(cases)),
]
test_summary = {}
for a, alpha0 in enumerate(alphas):
    rows = {
        c.name: [test["cases"][c.name]["per_seed"][a * seeds + s] for s in range(seeds)]
        for c in cases
    }
    succ = {k: np.array([r["success"] for r in v]) for k, v in rows.items()}
    coll = {k: np.array([r["collision_episodes"] for r in v]) for k, v in rows.items()}
    test_lines.append(
        f"| {alpha0} | "
        + " | ".join(f"{succ[c.name].mean():.3f} ± {succ[c.name].std():.3f}" for c in cases)
        + " | "
        + " | ".join(f"{coll[c.name].mean():.3f} ± {coll[c.name].std():.3f}" for c in cases)
        + " |"
    )
    test_summary[str(alpha0)] = {
        k: {"success": succ[k].tolist(), "collision_episodes": coll[k].tolist()} for k in rows
    }
test_table = "\n".join(test_lines)
print(
    f"checkpoint {chunk} ({chosen_steps:,.0f} env steps per run), {test_episodes} test scenes "
    "per case:\n" + test_table
)
summary.update(
    test_checkpoint=chunk,
    test_env_steps=chosen_steps,
    test_episodes=test_episodes,
    test=test_summary,
)
table = table + "\n\n" + test_table
(out / "alpha_ablation.md").write_text(table + "\n")
(out / "alpha_ablation.json").write_text(json.dumps(summary, indent=1) + "\n")
print(f"wrote {out / 'alpha_ablation.png'}, alpha_ablation.md, alpha_ablation.json")
