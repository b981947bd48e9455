"""Imitation learning (paper Fig. IL_perf): true local training at each training density, evaluated at
every evaluation density as `model` and `model+rule` beside the rule.

A local run is `run_up` with one intersection and `federation.server_lr = 1`: with a single update the
aggregate Σγₙwₙ is that update (γ = 1) and a server step of η = 1 returns it exactly, so every round
starts from the trainer's own model (its Adam moments are kept across rounds) — uninterrupted local
training in rounds. With the default η = 0.9 a one-trainer run would pull each round's model 10 % back
towards the previous round's.
"""

from __future__ import annotations

import math
from pathlib import Path

from experiments.runs import (
    curve_estimates, local_spec, loss_curve, ok, overall, per_run, performance, rule_mean, rule_performance,
)
from experiments.stats import Estimate, mean_ci, reduction_to_constant

PAPER_REDUCTION = 0.5571  # discomfort of the IL policy against the rule (Section V-C)


def specs(profile) -> list:
    return [local_spec(d, s) for d in profile.train_densities for s in range(profile.seeds)]


def local_runs(runner) -> dict[str, list[dict]]:
    """Training density (as text) → its local runs, one per seed (run once, shared with fl and rl)."""
    p = runner.profile
    return {f"{d:g}": [runner.train(local_spec(d, s)) for s in range(p.seeds)] for d in p.train_densities}


def run(runner) -> dict:
    p = runner.profile
    return analyse(local_runs(runner), runner.rule_rows(), list(p.eval_densities), p.local_steps)


def analyse(runs: dict[str, list[dict]], rule_rows: list[dict], densities: list[float], local_steps: int) -> dict:
    """Everything Fig. IL_perf and the report need, from the local runs' records and the rule's rows."""
    rule_disc, rule_v = rule_mean(rule_rows, "discomfort_per_step"), rule_mean(rule_rows, "mean_velocity")
    pooled = [r for rs in runs.values() for r in ok(rs)]
    mixed_rows = [row for r in pooled for row in r["evaluation"] if row["mode"] == "model+rule"]
    top = [max(densities)]
    return {
        "densities": densities,
        "runs": {d: [r["name"] for r in rs] for d, rs in runs.items()},
        "failed": [r["name"] for rs in runs.values() for r in rs if r.get("failed")],
        "rule": rule_performance(rule_rows, densities),
        "rule_means": {"discomfort_per_step": rule_disc, "mean_velocity": rule_v},
        "perf": {d: performance(rs, densities) for d, rs in runs.items()},
        "overall": {d: overall(rs) for d, rs in runs.items()},
        "loss": loss_curves(runs, local_steps),
        "loss_first_last": {d: [mean_ci([c[0] for c in curves]).as_dict(), mean_ci([c[-1] for c in curves]).as_dict()]
                            for d, rs in runs.items() if (curves := [loss_curve(r) for r in ok(rs) if loss_curve(r)])},
        "reduction": {
            "all": reduction_to_constant(per_run(pooled, "model+rule", "discomfort_per_step"), rule_disc).as_dict(),
            "by_density": {d: reduction_to_constant(per_run(rs, "model+rule", "discomfort_per_step"), rule_disc).as_dict()
                           for d, rs in runs.items() if ok(rs)},
        } if pooled else {},
        "model_rule_velocity_minus_rule": mean_ci([v - rule_v for v in per_run(pooled, "model+rule", "mean_velocity")]).as_dict()
        if pooled else None,
        "model_rule_collided": sum(row["collided"] for row in mixed_rows),
        "model_rule_vehicles": sum(row["vehicles"] for row in mixed_rows),
        "model_collision_at_top": {d: mean_ci(per_run(rs, "model", "collision_ratio", top)).as_dict()
                                   for d, rs in runs.items() if ok(rs)},
    }


def loss_curves(runs: dict[str, list[dict]], local_steps: int) -> dict[str, list[dict]]:
    """Training density → the trainer's loss per round (mean and CI over the runs), against gradient steps."""
    return {d: curve_estimates([loss_curve(r) for r in ok(rs)], local_steps) for d, rs in runs.items()}


def figures(result: dict, out: Path) -> list[str]:
    from experiments.plots import Panel, curves_figure, performance_figure

    series = {f"trained at {d}": perf for d, perf in result["perf"].items() if perf}
    performance_figure(out / "il_perf.png", "Fig. IL_perf: imitation learning, local training per density",
                       result["densities"], series, result["rule"], ("model", "model+rule"))
    curves_figure(out / "il_training.png", "imitation learning: training loss (trainer's mean batch loss per round)",
                  [Panel("IL loss, local training", "gradient steps", "loss (MSE to the rule)",
                         {f"trained at {d}": c for d, c in result["loss"].items()}, logy=True)])
    return ["il_perf.png", "il_training.png"]


def report(result: dict) -> str:
    from experiments.report import INDICATOR_HEADS, against_paper, claim, fmt, indicator_cells, table

    lines = ["## Imitation learning (Fig. IL_perf)\n",
             "One intersection per training density, trained alone (`federation.server_lr = 1`: the aggregate of "
             "its one update is that update); every final model driven on the held-out seeds at each evaluation "
             "density. Means ± half the 95 % interval over the training runs; indicators averaged over the "
             "evaluation densities. Figures: `il_perf.png`, `il_training.png`.\n"]
    rows = []
    for d, summary in result["overall"].items():
        if not summary:
            continue
        first, last = result["loss_first_last"].get(d, (None, None))
        rows.append([d, *indicator_cells(summary), f"{fmt(first, 4)} → {fmt(last, 4)}" if first else "—"])
    rule = result["rule_means"]
    rows.append(["rule", "—", "—", "—", "0" if not any(result["rule"]["collision_ratio"]) else "see rule part",
                 f"{rule['discomfort_per_step']:.3f}", f"{rule['mean_velocity']:.2f}", "—"])
    lines.append(table(["trained at", *INDICATOR_HEADS, "loss first → last round"], rows))
    lines.append("")
    if result["reduction"]:
        lines.append(against_paper("Discomfort of model+rule against the rule (reduction, all training densities)",
                                   result["reduction"]["all"], PAPER_REDUCTION))
        per = ", ".join(f"trained at {d}: {fmt(e, 1, pct=True)}" for d, e in result["reduction"]["by_density"].items())
        lines.append(f"By training density: {per}.\n")
    n, vehicles = result["model_rule_collided"], result["model_rule_vehicles"]
    lines.append(claim("rules make the IL model collision-free in all cases (model+rule).", n == 0,
                       f"model+rule collided {n} of {vehicles} vehicles over every run and evaluation density."))
    dv = result["model_rule_velocity_minus_rule"]
    if dv:
        lines.append(f"- Mean velocity of model+rule minus the rule's: {fmt(dv, 3)} m/s.")
    top = result["model_collision_at_top"]
    if top:
        lowest = min(top, key=float)
        others = {d: e for d, e in top.items() if d != lowest}
        evidence = ", ".join(f"trained at {d}: {fmt(e, 3)}" for d, e in top.items())
        low = Estimate.from_dict(top[lowest])
        if not all(e["mean"] == 0 for e in others.values()) or low.mean == 0:
            holds = False
        else:  # the low-density model's collisions must be larger than the noise
            holds = "cannot tell" if math.isnan(low.lo) else "reproduced" if low.lo > 0 else "not shown"
        lines.append(claim(f"only the model trained at low density collides (model alone, at {result['densities'][-1]:g}).",
                           holds, f"collision ratio {evidence}."))
    if result["failed"]:
        lines.append(f"\nFailed runs (left out): {', '.join(result['failed'])}.")
    return "\n".join(lines) + "\n"
