# ---
# jupyter:
#   jupytext:
#     formats: ipynb,py:percent
#     text_representation:
#       extension: .py
#       format_name: percent
#       format_version: '1.3'
#       jupytext_version: 1.19.7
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
# degrades slightly at the end, larger initial values do not (Section IV-A, Fig. 5). This
# notebook trains MASAC with four initial temperatures times several seeds **in one vmapped
# program** (`jax.jit(jax.vmap(trainer.train))` over a flattened `alphas x seeds` axis of
# `HParams`), then plots
#
# - (a) each robot's alpha over training, averaged over the seeds of each initial value;
# - (b) the training reward curves (mean episode team return) with their min-max spread over
#   seeds;
#
# and prints the final held-out success (`trainer.evaluate`, 100 random scenes from the
# evaluation key, disjoint from training) per initial alpha.
#
# The budget is set in the `parameters` cell (papermill convention). The environment variable
# `MASAC_ABLATION_BUDGET=tiny` switches to a seconds-long smoke budget (the test suite's);
# `MASAC_ABLATION_OUT` sets the output directory (default `out/alpha_ablation` in the
# repository). Run at the real budget, keeping the outputs in the notebook, with
#
#     .venv/bin/jupyter execute --inplace --timeout=-1 experiments/alpha_ablation.ipynb
#
# (about 2 hours on a 2-core CPU: the 12 runs of 150k steps share the cores, ~230 env steps/s
# in all). `jupytext --sync experiments/alpha_ablation.ipynb` keeps the paired `.py` in step
# after editing either file.

# %%
import dataclasses
import json
import os
import time
from pathlib import Path

import jax
import jax.numpy as jnp
import matplotlib.pyplot as plt
import numpy as np

import masac_jax
from masac_jax.config import PRESETS, config_to_dict
from masac_jax.train import make_train

# %% tags=["parameters"]
alphas = [0.01, 0.05, 0.1, 0.2]  # initial temperature of every robot
seeds = 2  # seeds per initial temperature
total_env_steps = 60_000  # per run, counted as world-steps
preset = "cpu"  # the TrainConfig the runs derive from (masac_jax.config.PRESETS)
# TrainConfig fields; the committed outputs use smaller networks than the cpu preset so that the
# 8 runs fit a few minutes of a 2-core CPU
config_overrides = {
    "iters_per_chunk": 250,
    "eval_episodes": 100,
    "actor_hidden": (64, 64),
    "critic_hidden": (128, 128),
}
env_overrides = {}  # EnvParams fields of the training world (the preset's otherwise)
base_seed = 0  # run s of every alpha trains with key PRNGKey(base_seed + s)
out_dir = os.environ.get("MASAC_ABLATION_OUT", "")  # "": out/alpha_ablation in the repository

budget = os.environ.get("MASAC_ABLATION_BUDGET", "real")
if budget == "tiny":  # seconds: exercises every cell, learns nothing
    seeds = 2
    total_env_steps = 224
    config_overrides = {
        "num_envs": 4,
        "warmup_env_steps": 64,
        "iters_per_chunk": 10,
        "buffer_size": 512,
        "batch_size": 32,
        "actor_hidden": (16,),
        "critic_hidden": (16, 16),
        "eval_episodes": 4,
    }
    env_overrides = {"episode_length": 10}  # so that every chunk ends some episodes
elif budget != "real":
    raise ValueError(f"MASAC_ABLATION_BUDGET must be 'real' or 'tiny', got {budget!r}")

# %%
fields = {
    "total_env_steps": int(total_env_steps),
    # replay never needs to hold more than one run's steps
    "buffer_size": min(PRESETS[preset].buffer_size, int(total_env_steps)),
    "seed": int(base_seed),
    "env": dataclasses.replace(PRESETS[preset].env, **env_overrides),
    **config_overrides,
}
config = dataclasses.replace(PRESETS[preset], **fields)
trainer = make_train(config)  # validates the config
num_alphas, runs = len(alphas), len(alphas) * seeds
print(
    f"{num_alphas} initial alphas x {seeds} seeds = {runs} runs in one program; per run "
    f"{config.total_env_steps} env steps ({config.num_chunks} chunks of "
    f"{config.iters_per_chunk} iterations after {config.warmup_env_steps} warm-up steps), "
    f"{config.num_robots} robots, {config.env.episode_length}-step episodes, "
    f"{jax.device_count()} {jax.default_backend()} device(s)"
)

# %% [markdown]
# ## Train every alpha x seed at once
#
# The flattened run axis is `alpha-major`: run `a * seeds + s` has initial temperature
# `alphas[a]` and key `PRNGKey(base_seed + s)`, so seed `s` of every alpha starts from the same
# networks, worlds and warm-up data (only the temperature differs).

# %%
hp0 = config.default_hparams()
alpha_per_run = np.repeat(np.asarray(alphas, np.float32), seeds)  # [A * S]
hp = jax.tree.map(lambda v: jnp.full((runs,), v, jnp.asarray(v).dtype), hp0)
hp = hp.replace(alpha_init=jnp.asarray(alpha_per_run))
keys = jnp.stack([jax.random.PRNGKey(base_seed + s) for s in range(seeds)] * num_alphas)

t0 = time.perf_counter()
train_fn = jax.jit(jax.vmap(trainer.train))
final_state, metrics = jax.block_until_ready(train_fn(keys, hp))
train_s = time.perf_counter() - t0
evals = jax.tree.map(np.asarray, jax.jit(jax.vmap(trainer.evaluate))(final_state))
metrics = jax.tree.map(np.asarray, metrics)  # leaves [A * S, chunks, ...]
print(
    f"trained and compiled in {train_s:.1f} s "
    f"({runs * config.total_env_steps / train_s:,.0f} env steps/s over all runs)"
)


def by_alpha(x: np.ndarray) -> np.ndarray:
    """[A * S, ...] -> [A, S, ...]"""
    return x.reshape((num_alphas, seeds) + x.shape[1:])


# Training returns and success are means over the episodes that ended in a chunk; chunks where
# some run finished none (only possible with tiny budgets) are left out of the curves.
ended = (metrics["episodes"] > 0).all(axis=0)  # [chunks]
steps = metrics["env_steps"][0][ended]  # env steps per run after each chunk
alpha_curve = by_alpha(metrics["alpha"][:, ended])  # [A, S, chunks, N]
ret_curve = by_alpha(metrics["return"][:, ended])  # [A, S, chunks]
succ_curve = by_alpha(metrics["success"][:, ended])  # [A, S, chunks]
final_success = by_alpha(evals["success"])  # [A, S]
final_collisions = by_alpha(evals["collision_episode"])  # [A, S]

# %% [markdown]
# ## Fig. 5: (a) the temperatures, (b) the reward curves

# %%
colors = plt.cm.viridis(np.linspace(0.0, 0.85, num_alphas))
styles = ["-", "--", ":", "-."]
n_robots = alpha_curve.shape[-1]
fig, (ax_a, ax_b, ax_c) = plt.subplots(1, 3, figsize=(16, 4.6))
for a, (alpha0, c) in enumerate(zip(alphas, colors, strict=True)):
    for i in range(n_robots):
        ax_a.plot(
            steps,
            alpha_curve[a, :, :, i].mean(0),
            styles[i % len(styles)],
            color=c,
            lw=1.5,
            label=f"alpha_init {alpha0}" if i == 0 else None,
        )
    for ax, curve in ((ax_b, ret_curve[a]), (ax_c, succ_curve[a])):
        ax.plot(steps, curve.mean(0), color=c, lw=1.8, label=f"alpha_init {alpha0}")
        ax.fill_between(steps, curve.min(0), curve.max(0), color=c, alpha=0.2, lw=0)
ax_a.set(
    xlabel="env steps per run",
    ylabel="temperature alpha_i (mean over seeds)",
    yscale="log",
    title="(a) self-tuned temperature of each robot",
)
ax_b.set(
    xlabel="env steps per run",
    ylabel="mean episode team return (training)",
    title=f"(b) reward curves, mean and min-max over {seeds} seeds",
)
ax_c.set(
    xlabel="env steps per run",
    ylabel="training success rate",
    title=f"training success, mean and min-max over {seeds} seeds",
    ylim=(-0.02, 1.02),
)
for ax in (ax_a, ax_b, ax_c):
    ax.grid(alpha=0.3)
robot_styles = [
    plt.Line2D([], [], color="k", ls=styles[i % len(styles)], label=f"robot {i}")
    for i in range(min(n_robots, len(styles)))
]
ax_a.add_artist(ax_a.legend(fontsize=7, loc="best", title="colour", title_fontsize=7))
ax_a.legend(handles=robot_styles, fontsize=7, loc="best", title="line", title_fontsize=7)
ax_b.legend(fontsize=8)
ax_c.legend(fontsize=8)
fig.suptitle(
    f"Initial temperature ablation: {seeds} seeds x {config.total_env_steps:,} env steps per run "
    f"(preset '{preset}', {config.num_robots} robots)"
)
fig.tight_layout()
repo = Path(masac_jax.__file__).resolve().parents[1]
out = Path(out_dir) if out_dir else repo / "out" / "alpha_ablation"
out.mkdir(parents=True, exist_ok=True)
fig.savefig(out / "alpha_ablation.png", dpi=120)
plt.show()

# %% [markdown]
# ## Final success per initial alpha
#
# Held-out evaluation of each run's final deterministic policy (`trainer.evaluate`:
# `config.eval_episodes` random scenes from the evaluation key), mean and standard deviation
# over the seeds; the training return is the mean of the last chunk.

# %%
lines = [
    "| alpha_init | eval success (mean ± std) | per seed | collision episodes | "
    "final alpha (mean over robots, seeds) | last-chunk training return |",
    "|---|---|---|---|---|---|",
]
for a, alpha0 in enumerate(alphas):
    s = final_success[a]
    lines.append(
        f"| {alpha0} | {s.mean():.3f} ± {s.std():.3f} | "
        + ", ".join(f"{v:.2f}" for v in s)
        + f" | {final_collisions[a].mean():.3f} | {alpha_curve[a, :, -1].mean():.4f} | "
        f"{ret_curve[a, :, -1].mean():.2f} |"
    )
table = "\n".join(lines)
print(table)
summary = {
    "budget": budget,
    "alphas": list(map(float, alphas)),
    "seeds": seeds,
    "train_seconds": train_s,
    "config": config_to_dict(config),
    "env_steps": steps.tolist(),
    "final_success": final_success.tolist(),
    "final_collision_episodes": final_collisions.tolist(),
    "alpha_curve_mean_over_seeds": alpha_curve.mean(1).tolist(),
    "return_curve": ret_curve.tolist(),
}
(out / "alpha_ablation.md").write_text(table + "\n")
(out / "alpha_ablation.json").write_text(json.dumps(summary, indent=1))
print(f"wrote {out / 'alpha_ablation.png'}, alpha_ablation.md, alpha_ablation.json")
