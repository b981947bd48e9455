"""The RL benchmark (paper Fig. RL_perf): DDPG (`experiments.rl.train_ddpg`) at each training density,
evaluated like the imitation-learned models, and compared with the local IL runs of the same density on
all three indicators, in `model` and `model+rule` modes."""

from __future__ import annotations

from pathlib import Path

from experiments import il
from experiments.runs import (
    INDICATORS, MODES, RLSpec, curve_estimates, ok, overall, per_run, performance,
    rule_performance,
)
from experiments.stats import welch


def specs(profile) -> list:
    return [RLSpec(d, s) for d in profile.train_densities for s in range(profile.seeds)] + il.specs(profile)


def run(runner) -> dict:
    p = runner.profile
    rl_runs = {f"{d:g}": [runner.train_rl(RLSpec(d, s)) for s in range(p.seeds)] for d in p.train_densities}
    return analyse(rl_runs, il.local_runs(runner), runner.rule_rows(), list(p.eval_densities), p.local_steps)


def analyse(rl_runs: dict[str, list[dict]], il_runs: dict[str, list[dict]], rule_rows: list[dict],
            densities: list[float], local_steps: int) -> dict:
    def curve(key: str) -> dict:
        return {d: curve_estimates([[row.get(key) for row in r["curve"]] for r in ok(rs)]) for d, rs in rl_runs.items()}

    comparisons = {d: {mode: {key: welch(per_run(il_runs[d], mode, key), per_run(rs, mode, key)).as_dict()
                              for key in INDICATORS} for mode in MODES}
                   for d, rs in rl_runs.items() if ok(rs) and ok(il_runs.get(d, []))}
    mixed = {name: sum(row["collided"] for r in ok(rs) for row in r["evaluation"] if row["mode"] == "model+rule")
             for name, rs in (("il", [r for v in il_runs.values() for r in v]), ("rl", [r for v in rl_runs.values() for r in v]))}
    return {
        "densities": densities,
        "runs": {d: [r["name"] for r in rs] for d, rs in rl_runs.items()},
        "il_runs": {d: [r["name"] for r in rs] for d, rs in il_runs.items()},
        "failed": [r["name"] for rs in rl_runs.values() for r in rs if r.get("failed")],
        "config": next((r["config"] for rs in rl_runs.values() for r in ok(rs)), {}),
        "rule": rule_performance(rule_rows, densities),
        "perf": {d: performance(rs, densities) for d, rs in rl_runs.items()},
        "overall": {d: overall(rs) for d, rs in rl_runs.items()},
        "il_overall": {d: overall(rs) for d, rs in il_runs.items()},
        "return": curve("return"),
        "critic_loss": curve("critic_loss"),
        "il_loss": il.loss_curves(il_runs, local_steps),
        "il_minus_rl": comparisons,
        "model_rule_collided": mixed,
    }


def figures(result: dict, out: Path) -> list[str]:
    from experiments.plots import Panel, curves_figure, performance_figure

    series = {f"DDPG trained at {d}": perf for d, perf in result["perf"].items() if perf}
    performance_figure(out / "rl_perf.png", "Fig. RL_perf: the DDPG benchmark, per training density",
                       result["densities"], series, result["rule"], MODES)
    curves_figure(out / "rl_training.png", "training: imitation learning (loss) beside DDPG (return, critic loss)", [
        Panel("IL: trainer loss", "gradient steps", "loss (MSE to the rule)",
              {f"IL at {d}": c for d, c in result["il_loss"].items()}, logy=True),
        Panel("DDPG: mean reward per transition", "episode", "return per step",
              {f"DDPG at {d}": c for d, c in result["return"].items()}),
        Panel("DDPG: critic loss", "episode", "critic loss (TD MSE)",
              {f"DDPG at {d}": c for d, c in result["critic_loss"].items()}, logy=True),
    ])
    return ["rl_perf.png", "rl_training.png"]


def report(result: dict) -> str:
    from experiments.report import INDICATOR_HEADS, claim, comparison_table, directional, indicator_cells, table, tally, winner

    episodes = result["config"].get("episodes")
    lines = ["## RL benchmark (Fig. RL_perf)\n",
             f"DDPG (`experiments/rl.py`), {episodes} episodes of {result['config'].get('episode_seconds', '?')} s per "
             "training density and seed, its actor driven like the IL models. Figures: `rl_perf.png`, "
             "`rl_training.png` (IL's loss beside DDPG's return and critic loss).\n"]
    rows = [[f"DDPG at {d}", *indicator_cells(s)] for d, s in result["overall"].items() if s]
    rows += [[f"IL at {d}", *indicator_cells(s)] for d, s in result["il_overall"].items() if s]
    lines += [table(["model", *INDICATOR_HEADS], rows), "", "IL − RL per training density (Welch, over the seeds):\n"]
    diffs = result["il_minus_rl"]
    lines += [comparison_table("trained at", [(d, mode, by_key) for d, by_mode in diffs.items() for mode, by_key in by_mode.items()],
                               "IL", "RL"), ""]
    for key, text in (("collision_ratio", "safety"), ("mean_velocity", "efficiency")):
        sides = [winner(by_mode["model"][key], key) for by_mode in diffs.values()]
        lines.append(claim(f"IL outperforms RL in {text} (model alone).", directional(sides),
                           tally(sides, "IL", "RL", "training densities") + "."))
    mixed = result["model_rule_collided"]
    lines.append(claim("with the rule mixed in (model+rule) the IL model is collision-free in all cases.", mixed["il"] == 0,
                       f"{mixed['il']} vehicles collided with IL models."))
    lines.append(claim("the rule mixed in cannot make the RL model collision-free.", mixed["rl"] > 0,
                       f"{mixed['rl']} vehicles collided with DDPG models."))
    if result["failed"]:
        lines.append(f"\nFailed runs (left out): {', '.join(result['failed'])}.")
    return "\n".join(lines) + "\n"
