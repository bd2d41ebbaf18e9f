"""Markdown tables of an evaluation's results, and the README's results tables regenerated.

    python -m experiments.report                      # the committed results as markdown
    python -m experiments.report out/eval/results.json
    python -m experiments.report --readme             # rewrite the tables in README.md and docs/
    python -m experiments.report --check              # exit 1 if any of them is stale

Every results table of ``README.md`` and ``docs/*.md`` stands between ``<!-- table:NAME -->``
and ``<!-- /table:NAME -->`` and is rendered by ``TABLES[NAME]`` from a committed results file
(``SOURCES``): the evaluation's ``docs/results/evaluate/results.json`` (written by ``python -m
experiments.evaluate --out docs/results/evaluate``) or the shipped policy's
``masac_jax/pretrained/eval.json`` (written by ``experiments.export_policy``), so no number is
copied by hand.
"""

from __future__ import annotations

import functools
import itertools
import json
import math
import re
from collections.abc import Callable
from pathlib import Path
from typing import Any

from experiments._cli import parser
from experiments.logs import read_rows
from experiments.paper import (
    BACKEND_LABELS,
    LEARNED_BASELINES,
    METHOD_NAMES,
    PAPER_TABLE_III,
    PAPER_TABLE_III_COLUMNS,
    PAPER_TABLE_V,
    PAPER_TABLE_V_COLUMNS,
)

__all__ = [
    "DOCUMENTS",
    "RESULTS",
    "SOURCES",
    "TABLES",
    "main",
    "render_document",
    "plan_breakdown_md",
    "alone_md",
    "alone_slack_md",
    "plan_speed_md",
    "validation_md",
    "training_curves_md",
    "stale_tables",
    "tables_markdown",
]

ROOT = Path(__file__).resolve().parents[1]
RESULTS = ROOT / "docs" / "results" / "evaluate" / "results.json"
"""The committed evaluation results most of the documents' tables come from."""
_BASELINE_SOURCES = {
    f"pretrained_{name}": ROOT / "masac_jax" / "pretrained" / name / "eval.json"
    for name in LEARNED_BASELINES
}
"""A shipped baseline policy's evaluation, by source name; absent until that policy is shipped."""
SOURCES = {
    "evaluate": RESULTS,
    "pretrained": ROOT / "masac_jax" / "pretrained" / "eval.json",
    **_BASELINE_SOURCES,
    "ablation": ROOT / "experiments" / "alpha_ablation.ipynb",
    "backend": ROOT / "docs" / "results" / "backend" / "targets.json",
    "plan_speed": ROOT / "docs" / "results" / "backend" / "speed.json",
    **{
        f"val_{path.stem.removesuffix('_val')}": path
        for path in sorted((ROOT / "docs" / "results" / "training").glob("*_val.json"))
    },
    "training_curves": ROOT / "docs" / "results" / "training",
    "evaluate_margin0": ROOT / "docs" / "results" / "evaluate_margin0" / "results.json",
    "alone": ROOT / "docs" / "results" / "evaluate" / "alone.json",
}
"""The committed results files, by name (a learned baseline's is absent until one is shipped)."""
DOCUMENTS = (ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md")))
"""The documents whose marked tables ``--readme`` rewrites."""
_MARKER = re.compile(
    r"(<!-- table:(?P<name>[a-z0-9_]+) -->\n)(?P<body>.*?)(<!-- /table:(?P=name) -->)", re.S
)


def _pm(sp: dict[str, float], fmt: str = ".3f", scale: float = 1.0) -> str:
    return f"{sp['mean'] * scale:{fmt}} ± {sp['std'] * scale:{fmt}}"


def _count(x: float) -> str:
    """A count that may be a mean over episodes: ``6`` or ``5.5``."""
    return f"{x:.0f}" if abs(x - round(x)) < 1e-4 else f"{x:.1f}"


def _caption(case: dict[str, Any]) -> str:
    n, t, e = case["num_robots"], case["episode_length"], case["episodes"]
    if case["scene_set"] == "random":
        scenes = f"{e} random {n}-robot scenes"
    else:
        scenes = f"{case['scene_set']}({n}), {e} episode{'s' if e > 1 else ''}"
        if case["jitter"]:
            scenes += f" jittered by {case['jitter']} m"
    return f"{scenes}, arena half-size {case['arena_half_size']:.2f} m, {t}-step episodes"


def _method_table(
    res: dict[str, Any], case_name: str, columns: tuple[str, ...], row: Callable[[dict], str]
) -> list[str]:
    """The caption and a table of one case: one row per method in the results' order,
    ``row(metrics)`` the cells after the label (empty for a method not implemented yet)."""
    case = res["cases"][case_name]
    lines = [
        f"**{_caption(case)}**",
        "",
        "| Method | " + " | ".join(columns) + " |",
        "|---" + "|---:" * len(columns) + "|",
    ]
    for name, m in res["methods"].items():
        if not m["implemented"]:
            lines.append(f"| {m['label']} | no trained policy shipped" + " |" * len(columns))
        elif name in case["methods"]:
            lines.append(f"| {m['label']} | {row(case['methods'][name])} |")
    return lines


TABLE3_COLUMNS = (
    "Avg total distance (m)",
    "Avg total time (steps)",
    "Avg total reward",
    "Collisions: pair-steps (episodes with any)",
    "Success",
    "Min distance (m)",
)


def _success(m: dict[str, Any]) -> str:
    """Success with its binomial standard error over the episodes, in percent."""
    p, n = m["success"], m["episodes"]
    return f"{100 * p:.1f} % (± {100 * math.sqrt(p * (1 - p) / n):.1f})"


def large_md(res: dict[str, Any]) -> str:
    """The large team: one batched call, its metrics and wall time."""
    big = res.get("large")
    if not big:
        return "No large team was evaluated (`--large 0`)."
    m, ref = big["summary"], big["reference"]
    return "\n".join(
        [
            f"**{_caption(big)}; {big['label']}, one batched call: {big['run_s']:.1f} s to run "
            f"(plus {big['compile_s']:.1f} s to compile) on {big['device']}**",
            "",
            "| Success | Robots at their goal | Collisions: pair-steps (episodes with any) | "
            "Avg total time (steps) | Straight-line total time (steps) | Min distance (m) |",
            "|---:|---:|---:|---:|---:|---:|",
            f"| {_success(m)} | {100 * m['reached_fraction']:.1f} % | {m['collisions']:.0f} "
            f"({100 * m['collision_episodes']:.0f} %) | {m['total_time']:.1f} | "
            f"{ref['total_time']:.1f} | {m['min_distance']:.3f} |",
        ]
    )


def table3_md(res: dict[str, Any]) -> str:
    """Table III for every random-scene case: one row per method, the spread over a training
    run's seeds, and the straight-line reference."""

    def row(m: dict[str, Any]) -> str:
        return (
            f"{m['total_distance']:.3f} | {m['total_time']:.2f} | {m['total_reward']:.2f} | "
            f"{m['collisions']:.0f} ({100 * m['collision_episodes']:.0f} %) | "
            f"{_success(m)} | {m['min_distance']:.3f}"
        )

    out = []
    for name in res["sections"]["table3"]:
        out += _method_table(res, name, TABLE3_COLUMNS, row)
        for run in res.get("runs") or []:
            sp = run["cases"][name]["spread"]
            out.append(
                f"| {run['label']}: mean ± std over {run['seeds']} seed(s) | "
                f"{_pm(sp['total_distance'])} | {_pm(sp['total_time'], '.2f')} | "
                f"{_pm(sp['total_reward'], '.2f')} | {_pm(sp['collisions'], '.1f')} "
                f"({_pm(sp['collision_episodes'], '.0f', 100)} %) | "
                f"{_pm(sp['success'], '.1f', 100)} % | {_pm(sp['min_distance'])} |"
            )
        ref = res["cases"][name]["reference"]
        out += [
            f"| Physical reference: straight line at full acceleration, others ignored | "
            f"{ref['total_distance']:.3f} | {ref['total_time']:.2f} | - | - | "
            f"{100 * ref['feasible']:.0f} % feasible | - |",
            "",
        ]
    return "\n".join(out).rstrip()


def seeds_md(res: dict[str, Any]) -> str:
    """Per seed of each training run, on each Table III case."""
    out = []
    for run in res.get("runs") or []:
        for name, entry in run["cases"].items():
            out += [
                f"**{_caption(res['cases'][name])}: each seed of {run['label']} "
                f"({run['run_dir']}, checkpoint chunk {run['chunk']}, chosen on validation)**",
                "",
                "| Seed | " + " | ".join(TABLE3_COLUMNS) + " |",
                "|---:" * (len(TABLE3_COLUMNS) + 1) + "|",
            ]
            for s, m in enumerate(entry["per_seed"]):
                out.append(
                    f"| {s} | {m['total_distance']:.3f} | {m['total_time']:.2f} | "
                    f"{m['total_reward']:.2f} | {m['collisions']:.0f} "
                    f"({100 * m['collision_episodes']:.0f} %) | {100 * m['success']:.1f} % | "
                    f"{m['min_distance']:.3f} |"
                )
            sp = entry["spread"]
            out += [
                f"| mean ± std | {_pm(sp['total_distance'])} | {_pm(sp['total_time'], '.2f')} | "
                f"{_pm(sp['total_reward'], '.2f')} | {_pm(sp['collisions'], '.1f')} "
                f"({_pm(sp['collision_episodes'], '.1f', 100)} %) | "
                f"{_pm(sp['success'], '.1f', 100)} % | {_pm(sp['min_distance'])} |",
                "",
            ]
    return "\n".join(out).rstrip() or "No training run was evaluated (`--runs`)."


def curves_md(res: dict[str, Any]) -> str:
    """The learning curves of each run: validation success (mean ± std over seeds) at a few
    world-step counts (the figure ``fig4_learning_curves.png`` has every evaluation)."""
    curves = res.get("learning_curves") or []
    if not curves:
        return "No training run was evaluated (`--runs`)."
    marks = sorted({t for c in curves for t in c["env_steps"]})
    marks = [marks[i] for i in sorted({round(j * (len(marks) - 1) / 4) for j in range(5)})]
    lines = [
        "| Run | " + " | ".join(f"{t / 1000:.0f}k steps" for t in marks) + " |",
        "|---" + "|---:" * len(marks) + "|",
    ]
    for c in curves:
        at = dict(zip(c["env_steps"], zip(c["mean"], c["std"], strict=True), strict=True))
        cells = [
            f"{100 * at[t][0]:.1f} ± {100 * at[t][1]:.1f} %" if t in at else "-" for t in marks
        ]
        seeds = len(c["per_seed"][0])
        lines.append(f"| {c['label']} ({seeds} seeds) | " + " | ".join(cells) + " |")
    return "\n".join(lines)


def runs_md(res: dict[str, Any]) -> str:
    """Each evaluated training run over its seeds, one row per run: success and the share of
    episodes with a collision on each Table III case, mean ± std over seeds (test scenes)."""
    runs = res.get("runs") or []
    if not runs:
        return "No training run was evaluated (`--runs`)."
    cases = res["sections"]["table3"]
    heads = [f"{res['cases'][c]['num_robots']} robots: success / collision episodes" for c in cases]
    lines = ["| Run | " + " | ".join(heads) + " |", "|---" + "|---:" * len(cases) + "|"]
    for run in runs:
        cells = []
        for c in cases:
            sp = run["cases"][c]["spread"]
            success, collided = sp["success"], sp["collision_episodes"]
            cells.append(f"{_pm(success, '.1f', 100)} % / {_pm(collided, '.1f', 100)} %")
        seeds = len(run["cases"][cases[0]]["per_seed"])
        lines.append(f"| {run['label']} ({seeds} seeds) | " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\n`{res['settings']['command']}`"


def scenes_md(res: dict[str, Any]) -> str:
    """The fixed scenes (Fig. 6 and Fig. 7): one table per case."""
    columns = (
        "Total distance (m)",
        "Average time (steps)",
        "Robots arrived",
        "Success",
        "Collision pair-steps",
        "Min distance (m)",
    )
    out = []
    for name in res["sections"]["scenes"]:
        case = res["cases"][name]
        n = case["num_robots"]

        def row(m: dict[str, Any], n: int = n) -> str:
            return (
                f"{m['total_distance']:.2f} | {m['average_time']:.1f} | "
                f"{_count(m['reached_fraction'] * n)}/{n} | {100 * m['success']:.0f} % | "
                f"{_count(m['collisions'])} | {m['min_distance']:.3f}"
            )

        out += _method_table(res, name, columns, row)
        ref = case["reference"]
        out += [
            f"| Straight line at full acceleration, others ignored | "
            f"{ref['total_distance']:.2f} | {ref['total_time'] / n:.1f} | - | - | - | - |",
            "",
        ]
    return "\n".join(out).rstrip()


def table5_md(res: dict[str, Any]) -> str:
    """Table V: the back-ends on one front-end's waypoints, one table per case."""
    t5 = res.get("table5")
    if not t5:
        return "Table V was not run (its front-end is not among the evaluated methods)."
    out = []
    for case in t5["cases"].values():
        what = "means over robots and scenes" if case["episodes"] > 1 else "means over robots"
        out += [
            f"**{t5['label']} waypoints of {_caption(case)} ({what})**",
            "",
            "| Method | cost_comfort | cost_smooth | cost_energy | L_distance (m) | "
            "min distance (m) | peak action (traj. > 1) | peak speed (m/s) | QP converged | "
            "fallbacks | max violation | scenes stretched |",
            "|---|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|",
        ]
        for b, r in case["backends"].items():
            drive = (
                f"{r['peak_action']:.2f} ({100 * r['over_action']:.1f} %) | {r['peak_speed']:.2f}"
                if "peak_action" in r
                else "- | -"
            )
            out.append(
                f"| {BACKEND_LABELS[b]} | {r['cost_comfort']:.2e} | {r['cost_smooth']:.2f} | "
                f"{r['cost_energy']:.3g} | {r['path_length']:.3f} | "
                f"{r['min_distance_smooth']:.3f} | {drive} | {100 * r['converged']:.0f} % | "
                f"{r['fallbacks']}/{r['trajectories']} | {r['max_violation']:.3f} | "
                + (f"{r['stretched']}/{r['scenes']} |" if "stretched" in r else "- |")
            )
        first = next(iter(case["backends"].values()))
        out += [
            "",
            f"Front-end waypoints' own minimum distance: {first['min_distance_waypoints']:.3f} m.",
            "",
        ]
    cmd = res.get("settings", {}).get("table5_command")
    if cmd:
        out.append(f"Table V measured again on its own: `{cmd}`.")
    return "\n".join(out).rstrip()


def paper_table3_md(res: dict[str, Any] | None = None) -> str:
    """The paper's Table III as printed."""
    head = "| Method | " + " | ".join(PAPER_TABLE_III_COLUMNS) + " |"
    lines = [head, "|---" + "|---:" * len(PAPER_TABLE_III_COLUMNS) + "|"]
    for k, v in PAPER_TABLE_III.items():
        lines.append(f"| {METHOD_NAMES[k]} (paper) | " + " | ".join(v) + " |")
    return "\n".join(lines)


def paper_table5_md(res: dict[str, Any] | None = None) -> str:
    """The paper's Table V as printed."""
    lines = [
        "| Method | " + " | ".join(PAPER_TABLE_V_COLUMNS) + " |",
        "|---" + "|---:" * len(PAPER_TABLE_V_COLUMNS) + "|",
    ]
    for b, v in PAPER_TABLE_V.items():
        lines.append(
            f"| {BACKEND_LABELS[b]} (paper) | {v[0]:.3e} | {v[1]:.3f} | {v[2]:.3f} | {v[3]:.3f} |"
        )
    return "\n".join(lines)


def pretrained_md(ev: dict[str, Any] | None, learner: str = "masac") -> str:
    """A shipped policy's own evaluation (its ``eval.json``), one row per case."""
    if ev is None:
        return (
            f"No {learner} policy is shipped: `python -m experiments.train --algo {learner} "
            f"--seeds 3 --out runs/{learner}` then `python -m experiments.export_policy "
            f"runs/{learner} --out masac_jax/pretrained/{learner}`."
        )
    src = ev["source"]
    name = METHOD_NAMES.get(src.get("algorithm", learner), learner)
    lines = [
        f"**The shipped {name} policy: run {src['run_dir']}, seed {src['seed']}, checkpoint "
        f"chunk {src['chunk']}; test scenes**",
        "",
        "| Scenes | Success | Episodes with a collision | Collision pair-steps | "
        "Avg total distance (m) | Avg total time (steps) | Min distance (m) |",
        "|---|---:|---:|---:|---:|---:|---:|",
    ]
    for name, m in ev["metrics"].items():
        if "scenario" in m:
            what = "random" if m["scenario"] == "random" else f"{m['scenario']}, jittered"
            scenes = (
                f"{name}: {m['episodes']} {what}, {m['num_robots']} robots, "
                f"{2 * m['arena_half_size']:.2f} m, {m['episode_length']} steps"
            )
        else:
            scenes = f"{name} ({m['episodes']})"
        lines.append(
            f"| {scenes} | {100 * m['success']:.0f} % | {100 * m['collision_episode']:.0f} % | "
            f"{m['collisions']:.0f} | {m['total_distance']:.2f} | {m['total_time']:.1f} | "
            f"{m['min_distance']:.3f} |"
        )
    return "\n".join(lines)


def ablation_md(notebook: dict[str, Any]) -> str:
    """The tables the executed alpha-init ablation notebook printed (its committed output), each
    after the line the notebook printed above it, if any."""
    tables = []
    for cell in notebook["cells"]:
        for out in cell.get("outputs", []):
            lines = "".join(out.get("text", "")).splitlines()
            for i, line in enumerate(lines):
                if line.startswith("| alpha_init"):
                    rows = list(itertools.takewhile(lambda x: x.startswith("|"), lines[i:]))
                    caption = lines[i - 1] if i and not lines[i - 1].startswith("|") else ""
                    tables.append(f"{caption}\n\n" * bool(caption) + "\n".join(rows))
    if tables:
        return "\n\n".join(tables)
    return (
        "The committed notebook holds no executed output: run the ablation and execute it "
        "(the commands above) to fill this table."
    )


def backend_targets_md(res: dict[str, Any]) -> str:
    """The back-end's separation and drivability targets (``bench_plan --targets --out``)."""
    lines = [
        "| robots, arena, steps | back-end | scenes broken (of those whose waypoints keep the "
        "safe distance) | min distance there (m) | trajectories needing action > 1 | peak action "
        "| speed > max | driven world off the plan (m) |",
        "|---|---|---:|---:|---:|---:|---:|---:|",
    ]
    for size in res["sizes"]:
        where = f"{size['robots']}, {size['arena']:g} m, {size['steps']}"
        for key, name in (("paper", "paper's QP"), ("ours", "world rows (ours)")):
            b = size["backends"][key]
            md = "–" if b["min_distance_kept"] is None else f"{b['min_distance_kept']:.3f}"
            broken = f"{b['broken']} / {size['kept']}"
            lines.append(
                f"| {where} | {name} | {f'**{broken}**' if key == 'ours' else broken} | {md} | "
                f"{100 * b['action_over']:.1f} % | {b['peak_action']:.3f} | "
                f"{100 * b['speed_over']:.1f} % | {b['drive_deviation']:.4f} |"
            )
    return "\n".join(lines)


def backend_status_md(res: dict[str, Any]) -> str:
    """The default back-end's status and snap cost on the targets' scenes (and, for a whole
    results file, the command that wrote it)."""
    lines = [
        "| robots | trajectories | converged / max. iterations / infeasible (reason) | feasible "
        "| scenes not feasible on the front-end's timing | of those, stretched (factor: count) "
        "| scenes with a fallback | snap vs. no separation rows: median, max, within 2 % | "
        "snap vs. paper's QP: median, within 2 % | safe / relaxed / crowded / separation row "
        "binding (trajectories) | interior-point steps: median, max |",
        "|---:|---:|---|---:|---:|---|---:|---|---|---|---|",
    ]
    for size in res["sizes"]:
        st, sn = size["status"], size["snap"]
        r = st["reasons"]
        reasons = f"{r.get('CONVERGED', 0)} / {r.get('MAX_ITER', 0)} / {r.get('INFEASIBLE', 0)}"
        stretched = ", ".join(f"{k}: {v}" for k, v in st["retimed"].items()) or "none"

        def snap(d: dict[str, Any], full: bool) -> str:
            if not d["trajectories"]:
                return "–"
            mid = f", {100 * d['max']:+.2f} %" if full else ""
            return f"{100 * d['median']:+.2f} %{mid}, {100 * d['within_2pct']:.0f} %"

        lines.append(
            f"| {size['robots']} | {st['trajectories']} | {reasons} | {100 * st['feasible']:.1f} %"
            f" | {st['scenes_infeasible_on_timing']} / {size['scenes']} | {stretched} | "
            f"{st['scenes_fallback']} | {snap(sn['no_separation'], True)} | "
            f"{snap(sn['paper'], False)} | {round(st['safe'] * st['trajectories'])} / "
            f"{st['relaxed']} / {st['crowded']} / {st['separation_binding']} | "
            f"{st['ipm_median']:.0f}, {st['ipm_max']} |"
        )
    if "command" not in res:  # one size, printed by the benchmark itself
        return "\n".join(lines)
    return "\n".join(lines) + (
        f"\n\n`{res['command']}`: {res['seconds']} s on {res['device']}, solver "
        f"`{res['solver']}`, scenes from root key {res['seed']}."
    )


def plan_speed_md(res: dict[str, Any]) -> str:
    """``HybridPlanner.plan``'s time per scene by batch size against RVO2 (``bench_plan --out``;
    for a whole results file, the command and machine that wrote it)."""
    sp = res.get("speed", res)
    one = sp["batches"][0]["planner_ms"]
    dense = all("dense_ms" in b for b in sp["batches"])
    extra = " dense Newton system (ms/scene) | dense / planner |" if dense else ""
    lines = [
        f"| batch (scenes per call) | planner (ms/scene) | front-end only (ms/scene) | RVO2 "
        f"(ms/scene) | planner / RVO2 | per scene against batch {sp['batches'][0]['batch']} | "
        f"scenes stretched (of {sp['scenes']}) |{extra}",
        "|---:|---:|---:|---:|---:|---:|---:|" + ("---:|---:|" if dense else ""),
    ]
    for b in sp["batches"]:
        cells = f" {b['dense_ms']:.2f} | {b['dense_ms'] / b['planner_ms']:.2f} |" if dense else ""
        lines.append(
            f"| {b['batch']} | {b['planner_ms']:.2f} | {b['frontend_ms']:.2f} | "
            f"{sp['rvo2_ms']:.3f} | {b['planner_ms'] / sp['rvo2_ms']:.1f} | "
            f"{b['planner_ms'] / one:.2f} | {b['stretched']} |{cells}"
        )
    if "command" not in res:
        return "\n".join(lines)
    return "\n".join(lines) + (
        f"\n\n`{res['command']}`: {res['seconds']} s on {res['device']} ({res['machine']}, jax "
        f"{res['jax']}), solver `{res['solver']}`, {sp['scenes']} scenes from root key "
        f"{res['seed']}, median of {sp['reps']} passes."
    )


def plan_breakdown_md(res: dict[str, Any]) -> str:
    """One ``plan`` call's time by program (``bench_plan --breakdown``): each program alone per
    scene of the call and as a share of the whole call, the host's remainder, and the interior
    point's iterations."""
    bd = res.get("speed", res)["breakdown"]
    whole = bd["plan_ms_per_scene"]
    lines = [
        f"| part of one `plan` call on {bd['scenes']} scenes | scenes | batch | ms per scene of "
        "the call | share of the call |",
        "|---|---:|---:|---:|---:|",
    ]
    for st in bd["stages"]:
        done = f" ({st['feasible']} feasible)" if "feasible" in st else ""
        lines.append(
            f"| {st['stage']}{done} | {st['scenes']} | {st['batch']} | "
            f"{st['ms_per_scene']:.2f} | {100 * st['ms_per_scene'] / whole:.0f} % |"
        )
    rest = whole - sum(st["ms_per_scene"] for st in bd["stages"])
    lines.append(
        f"| the whole call less its programs (the host's part: validation, the stretching's "
        f"bookkeeping, dispatch; and the timing's spread) | | | {rest:.2f} | "
        f"{100 * rest / whole:.0f} % |"
    )
    lines.append(f"| the whole call | {bd['scenes']} | {bd['scenes']} | {whole:.2f} | 100 % |")
    it = bd["iterations"]
    return "\n".join(lines) + (
        f"\n\nInterior-point iterations per trajectory on the front-end's timing: mean "
        f"{it['mean']:.1f}, median {it['median']:g}, 90th percentile {it['p90']:g}, max "
        f"{it['max']}; the slowest of each group of {it['group']} trajectories (how long the "
        f"group's last, compacted stage runs, `qp.solvers.IPM_STAGES`): "
        f"{it['group_slowest_mean']:.1f} on average. Medians of {bd['reps']} "
        "rounds, each calling every program alone and then the whole call."
    )


def alone_md(res: dict[str, Any]) -> str:
    """Each team size's test scenes with the team and with each robot alone
    (``experiments.alone --out``)."""
    lines = [
        "| random scenes | scenes | success with the team | success with each robot alone | "
        "straight line: every robot can arrive | straight line: the slowest robot's steps "
        "(median scene) | failed with the team | of them failed alone too | steps over the "
        "straight line, alone (mean per robot) |",
        "|---|---:|---:|---:|---:|---:|---:|---:|---:|",
    ]
    for c in res["cases"]:
        lines.append(
            f"| {c['num_robots']} robots, arena half-size {c['arena_half_size']:.2f} m, "
            f"{c['episode_length']} steps | {c['episodes']} | {100 * c['team_success']:.1f} % | "
            f"{100 * c['alone_success']:.1f} % | {100 * c['straight_line_feasible']:.1f} % | "
            f"{c['straight_line_slowest_median']:g} | "
            f"{c['team_failed']} | {c['team_failed_alone_too']} | "
            + ("-" if c["alone_steps_over_line"] is None else f"{c['alone_steps_over_line']:.2f}")
            + " |"
        )
    if "command" not in res:
        return "\n".join(lines)
    return "\n".join(lines) + f"\n\n`{res['command']}` ({res['policy']}): {res['seconds']} s."


def alone_slack_md(res: dict[str, Any]) -> str:
    """Success with the team and alone by the scene's slack: the bins of ``by_slack``
    (``experiments.alone --out``), the slowest robot's straight line as a share of the
    episode."""
    bins = res["cases"][0]["by_slack"]

    def head(b: dict[str, Any]) -> str:
        lo, hi = round(100 * b["from"]), b["to"]
        if lo == 0:
            return f"under {round(100 * hi)} % of the episode"
        return f"{lo} % and over" if hi is None else f"{lo} to {round(100 * hi)} %"

    lines = [
        "| team (with the team / alone, and the bin's scenes) | "
        + " | ".join(head(b) for b in bins)
        + " |",
        "|---|" + "---:|" * len(bins),
    ]
    for c in res["cases"]:
        cells = [
            "-"
            if b["scenes"] == 0
            else f"{100 * b['team_success']:.1f} / {100 * b['alone_success']:.1f} % ({b['scenes']})"
            for b in c["by_slack"]
        ]
        lines.append(
            f"| {c['num_robots']} robots, {c['episodes']} scenes | " + " | ".join(cells) + " |"
        )
    return "\n".join(lines)


def validation_md(res: dict[str, Any]) -> str:
    """Validation success / collision-episode share per case, mean over each run's seeds at its
    validation-chosen checkpoint (``experiments.compare_validation --out``), and its command."""
    return _means_table(res["means"], res["command"], lambda m: f"{m[0]:.3f} / {100 * m[1]:.1f} %")


def _means_table(means: dict[str, dict], command: str, cell: Callable[[Any], str]) -> str:
    """A ``compare_validation`` table: one row per run (``means``: its label to its value per
    case), ``cell`` of each value, and the command."""
    cases = list(next(iter(means.values())))
    lines = ["| run | " + " | ".join(cases) + " |", "|---|" + "---|" * len(cases)]
    for run, per_case in means.items():
        name, _, rest = run.partition(", ")
        cells = [cell(per_case[c]) for c in cases]
        lines.append(f"| `{name}`, {rest} | " + " | ".join(cells) + " |")
    return "\n".join(lines) + f"\n\n`{command}`"


def failures_md(res: dict[str, Any]) -> str:
    """How the robots that never reached their goal ended, per case, mean over each run's seeds
    (``experiments.compare_validation --failures``): the shares of all robots that ended stalled
    and still moving, and the distance a failed robot had left."""
    means = res.get("failure_means")
    if not means:
        return "This comparison was run without `--failures`."
    return _means_table(
        means,
        res["command"],
        lambda f: (
            f"{100 * f['stalled']:.1f} % / {100 * f['moving']:.1f} % / {f['distance_left']:.2f} m"
        ),
    )


SHIPPED_CURVES = (
    ("aavgf2long", "`cpu` preset (`runs/aavgf2long`, shipped)"),
    ("ctg99long", "without the forfeit and the average (`runs/ctg99long`)"),
    ("ct3", "discount 0.97 (`runs/ct3`)"),
    ("g97long", "bootstrap through collisions, 500k (`runs/g97long`)"),
    ("ar125long", "gamma 0.95 (`runs/ar125long`)"),
    ("s12x3", "`action_range=1`, 300k (`runs/s12x3`)"),
    ("cpu3mp", "6 slots (`runs/cpu3mp`)"),
)
"""The runs of the shipped policy's training-curve table: ``*_eval.csv`` stem and row label."""
CURVE_STEPS = (
    106_000, 138_000, 170_000, 202_000, 234_000, 266_000, 298_000,
    330_000, 362_000, 394_000, 426_000, 458_000, 490_000, 502_000,
)  # fmt: skip
"""Its columns, in world-steps."""


def _read_eval_csv(path: Path) -> list[dict[str, float]]:
    return [{k: float(v) for k, v in row.items()} for row in read_rows(path)]


def training_curves_md(
    runs: dict[str, list[dict[str, float]]],
    rows: tuple[tuple[str, str], ...] = SHIPPED_CURVES,
    steps: tuple[int, ...] = CURVE_STEPS,
    cases: tuple[str, ...] = ("random3", "random6"),
) -> str:
    """Validation success / collision-episode share along training runs (``runs``: each
    ``docs/results/training/NAME_eval.csv`` by ``NAME``): at each world-step count, the mean over
    the run's seeds of the mean over ``cases``; ``-`` where the run has no evaluation there."""
    lines = [
        "| world-steps | " + " | ".join(f"{t // 1000}k" for t in steps) + " |",
        "|---" + "|---:" * len(steps) + "|",
    ]
    for name, label in rows:
        cells = []
        for t in steps:
            at = [r for r in runs[name] if r["env_steps"] == t]
            if not at:
                cells.append("-")
                continue
            mean = lambda m, at=at: (
                sum(r[f"{c}/{m}"] for r in at for c in cases) / (len(at) * len(cases))
            )
            cells.append(f"{mean('success'):.2f} / {mean('collision_episode'):.2f}")
        lines.append(f"| {label} | " + " | ".join(cells) + " |")
    files = ", ".join(f"`{name}_eval.csv`" for name, _ in rows)
    return "\n".join(lines) + f"\n\nFrom {files} in `docs/results/training/`."


TABLES: dict[str, tuple[str, Callable[[dict[str, Any]], str]]] = {
    "table3": ("evaluate", table3_md),
    "seeds": ("evaluate", seeds_md),
    "curves": ("evaluate", curves_md),
    "scenes": ("evaluate", scenes_md),
    "large": ("evaluate", large_md),
    "table5": ("evaluate", table5_md),
    "paper_table3": ("evaluate", paper_table3_md),
    "paper_table5": ("evaluate", paper_table5_md),
    "pretrained": ("pretrained", pretrained_md),
    **{
        f"pretrained_{n}": (f"pretrained_{n}", functools.partial(pretrained_md, learner=n))
        for n in LEARNED_BASELINES
    },
    "ablation": ("ablation", ablation_md),
    "backend_targets": ("backend", backend_targets_md),
    "backend_status": ("backend", backend_status_md),
    "plan_speed": ("plan_speed", plan_speed_md),
    "plan_breakdown": ("plan_speed", plan_breakdown_md),
    "alone": ("alone", alone_md),
    "alone_slack": ("alone", alone_slack_md),
    **{name: (name, validation_md) for name in SOURCES if name.startswith("val_")},
    **{f"failures_{name[4:]}": (name, failures_md) for name in SOURCES if name.startswith("val_")},
    "training_curves": ("training_curves", training_curves_md),
    "curves_margin0": ("evaluate_margin0", curves_md),
    "runs_margin0": ("evaluate_margin0", runs_md),
}
"""The tables a document can mark: the results file (``SOURCES``) and the renderer of each."""


def _notes(res: dict[str, Any]) -> str:
    s = res["settings"]
    return (
        "Avg total distance: path length summed over the robots up to each one's first arrival "
        "(the whole path if it never arrives). Avg total time: steps to first arrival summed "
        "over the robots (the episode length for a robot that never arrives), averaged over the "
        f"scenes; one step is {s['dt']} s; average time: the same per robot. Reward: Eq. (13) "
        "with the world's default weights for every method, summed over robots and steps. "
        "Collisions: robot-pair-steps closer than safe_distance = "
        f"{s['safe_distance']} m over all scenes, and in brackets the share of scenes with any. "
        "Success: every robot within goal_radius at some step. Min distance: the smallest centre "
        "distance over all scenes.\n\n"
        "Physical reference: every robot alone drives its straight line from rest at full "
        "acceleration (the direction scaled so that its larger component saturates the per-axis "
        "action clip), with the world's damping and speed cap, until it is within goal_radius; "
        "time capped at the episode length like the metric; distance: straight-line length "
        "minus goal_radius. 'Feasible': share of scenes where every robot can arrive within the "
        "episode at all.\n\n"
        "ORCA runs in the same double-integrator world: its velocity is tracked by an "
        "acceleration command, and its speed disc is the world's terminal speed under full "
        f"acceleration along an axis, max_accel dt / damping = {s['orca_speed']:.2f} m/s (a "
        "policy saturating both axes reaches "
        f"{s['orca_speed'] * math.sqrt(2):.2f} m/s along a diagonal). WORLD_TUNED = "
        + ", ".join(f"{k}={v}" for k, v in s["world_tuned"].items())
        + ".\n\nTable V: metrics per robot trajectory, waypoints held at the goal once reached, "
        "sampled every r = 0.05 s (Table IV); min distance: smallest pairwise distance of the "
        "smooth trajectories sampled every 0.01 s; peak action: the largest per-axis action "
        "|a + (damping/dt) v| / max_accel the world's robots need to follow a plan (every "
        "0.01 s; above 1 no robot of the world can follow it), with the share of trajectories "
        "above 1; peak speed: the largest |v|; fallbacks: trajectories whose QP did not "
        "converge (they keep the solver's best feasible point, else its least-violating one); "
        "max violation: of the safety-zone and dynamic bounds, "
        "relative to the bound."
    )


def tables_markdown(res: dict[str, Any]) -> str:
    """The whole report (``tables.md``): every table with its notes."""
    s = res["settings"]
    parts = [
        "# Section IV reproduced: Table III, Fig. 6, Fig. 7, Table V",
        "",
        f"Generated by `{s['command']}` in {s['runtime_s']:.0f} s.",
        "",
        "## Table III",
        "",
        table3_md(res),
        "",
        seeds_md(res),
        "",
        "Learning curves (validation success; `fig4_learning_curves.png`):",
        "",
        curves_md(res),
        "",
        "The paper's Table III (its own world and reward; not comparable number for number):",
        "",
        paper_table3_md(),
        "",
        "## The fixed scenes (Fig. 6, Fig. 7)",
        "",
        scenes_md(res),
        "",
        "## A large team",
        "",
        large_md(res),
        "",
        "## Table V",
        "",
        table5_md(res),
        "",
        "The paper's Table V (its discretization is not given):",
        "",
        paper_table5_md(),
        "",
        "## Notes",
        "",
        _notes(res),
    ]
    return "\n".join(parts) + "\n"


def _load_sources(sources: dict[str, Path]) -> dict[str, dict[str, Any] | None]:
    """Each source's contents; ``None`` for a shipped baseline's evaluation that is absent."""
    out: dict[str, Any] = {}
    for name, path in sources.items():
        if path.is_dir():  # the training runs' validation curves, by run name
            out[name] = {
                p.stem.removesuffix("_eval"): _read_eval_csv(p)
                for p in sorted(path.glob("*_eval.csv"))
            }
        elif path.exists() or name not in _BASELINE_SOURCES:
            out[name] = json.loads(path.read_text())
        else:
            out[name] = None
    return out


def render_document(text: str, data: dict[str, dict[str, Any]], where: str = "document") -> str:
    """``text`` with every marked table re-rendered from ``data`` (the results of each source).
    Raises ``ValueError`` naming ``where`` for an unknown table name or an unbalanced marker."""
    opened = re.findall(r"<!-- table:([a-z0-9_]+) -->", text)
    closed = re.findall(r"<!-- /table:([a-z0-9_]+) -->", text)
    if sorted(opened) != sorted(closed) or len(_MARKER.findall(text)) != len(opened):
        raise ValueError(f"{where}: unbalanced table markers (opened {opened}, closed {closed})")
    unknown = sorted(set(opened) - set(TABLES))
    if unknown:
        raise ValueError(f"{where}: unknown tables {unknown}; valid: {sorted(TABLES)}")

    def render(m: re.Match) -> str:
        source, fn = TABLES[m["name"]]
        return f"{m[1]}{fn(data[source])}\n{m[4]}"

    return _MARKER.sub(render, text)


def stale_tables(
    documents: tuple[Path, ...] = DOCUMENTS,
    sources: dict[str, Path] | None = None,
    write: bool = False,
) -> list[str]:
    """``document: table`` for every marked table that differs from its rendering from the
    results files (``SOURCES`` by default); the documents are rewritten in place when
    ``write``."""
    data = _load_sources(SOURCES if sources is None else sources)
    stale = []
    for doc in documents:
        text = doc.read_text()
        new = render_document(text, data, str(doc))
        old = [m["body"] for m in _MARKER.finditer(text)]
        for m, body in zip(_MARKER.finditer(new), old, strict=True):
            if m["body"] != body:
                where = doc.relative_to(ROOT) if doc.is_relative_to(ROOT) else doc
                stale.append(f"{where}: {m['name']}")
        if write and new != text:
            doc.write_text(new)
    return stale


def _parser():
    ap = parser("report", __doc__)
    ap.add_argument(
        "results",
        nargs="?",
        type=Path,
        default=RESULTS,
        help=f"a results.json of experiments.evaluate (default: {RESULTS.relative_to(ROOT)})",
    )
    group = ap.add_mutually_exclusive_group()
    group.add_argument(
        "--readme",
        action="store_true",
        help="rewrite the marked tables of README.md and docs/*.md from the committed results",
    )
    group.add_argument(
        "--check",
        action="store_true",
        help="exit with status 1, naming them, if any marked table differs from its results",
    )
    return ap


def main(argv: list[str] | None = None) -> list[str]:
    """Prints the report, or rewrites (``--readme``) or checks (``--check``) the documents'
    tables; returns the stale ones."""
    a = _parser().parse_args(argv)
    if not (a.readme or a.check):
        print(tables_markdown(json.loads(a.results.read_text())), end="")
        return []
    sources = {**SOURCES, "evaluate": a.results}
    stale = stale_tables(sources=sources, write=a.readme)
    if a.check and stale:
        raise SystemExit(
            "stale tables (run `python -m experiments.report --readme`):\n  " + "\n  ".join(stale)
        )
    print(f"{'rewrote' if a.readme else 'up to date'}: {', '.join(stale) or 'all tables'}")
    return stale


if __name__ == "__main__":
    main()
