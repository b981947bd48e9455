"""Federated against local training (paper Fig. FL_perf): one federation over the training densities'
intersections per aggregation strategy (`density` 1:3:5:7, `uniform` = the paper's same-proportion,
`samples` = FedAvg), against the true local runs of the imitation-learning part (one intersection, no
federation: see `experiments.il`). Every final model is evaluated like il's."""

from __future__ import annotations

from itertools import combinations
from pathlib import Path

from experiments import il
from experiments.runs import (
    INDICATORS, MODES, federated_spec, fleet, ok, overall, per_run, performance, rule_performance,
)
from experiments.stats import reduction, welch

STRATEGIES = ("density", "uniform", "samples")
PAPER_REDUCTION = 0.4137  # discomfort of the federated model against a policy trained at one density


def fed_spec(profile, strategy: str, seed: int):
    return federated_spec(fleet(profile.train_densities), seed, **{"federation.strategy": strategy})


def specs(profile) -> list:
    return [fed_spec(profile, st, s) for st in STRATEGIES for s in range(profile.seeds)] + il.specs(profile)


def run(runner) -> dict:
    p = runner.profile
    fed = {st: [runner.train(fed_spec(p, st, s)) for s in range(p.seeds)] for st in STRATEGIES}
    return analyse(fed, il.local_runs(runner), runner.rule_rows(), list(p.eval_densities))


def analyse(fed: dict[str, list[dict]], local: dict[str, list[dict]], rule_rows: list[dict], densities: list[float]) -> dict:
    def diffs(a: list[dict], b: list[dict]) -> dict:
        return {mode: {key: welch(per_run(a, mode, key), per_run(b, mode, key)).as_dict() for key in INDICATORS} for mode in MODES}

    present = {st: rs for st, rs in fed.items() if ok(rs)}
    return {
        "densities": densities,
        "runs": {st: [r["name"] for r in rs] for st, rs in fed.items()},
        "local_runs": {d: [r["name"] for r in rs] for d, rs in local.items()},
        "failed": [r["name"] for rs in fed.values() for r in rs if r.get("failed")],
        "rule": rule_performance(rule_rows, densities),
        "perf": {**{f"federated, {st}": performance(rs, densities) for st, rs in fed.items()},
                 **{f"local {d}": performance(rs, densities) for d, rs in local.items()}},
        "overall": {**{f"federated, {st}": overall(rs) for st, rs in fed.items()},
                    **{f"local {d}": overall(rs) for d, rs in local.items()}},
        "strategy_differences": {f"{a} − {b}": diffs(fed[a], fed[b]) for a, b in combinations(STRATEGIES, 2)
                                 if a in present and b in present},
        "federated_minus_local": {d: diffs(fed["density"], rs) for d, rs in local.items() if ok(rs) and "density" in present},
        "discomfort_reduction": {mode: {d: reduction(per_run(fed["density"], mode, "discomfort_per_step"),
                                                     per_run(rs, mode, "discomfort_per_step")).as_dict()
                                        for d, rs in local.items() if ok(rs)}
                                 for mode in MODES} if "density" in present else {},
    }


def figures(result: dict, out: Path) -> list[str]:
    from experiments.plots import performance_figure

    series = {label: perf for label, perf in result["perf"].items() if perf}
    performance_figure(out / "fl_perf.png", "Fig. FL_perf: federated (per strategy) against local training (dashed)",
                       result["densities"], series, result["rule"], MODES, dashed=[s for s in series if s.startswith("local")])
    return ["fl_perf.png"]


def report(result: dict) -> str:
    from experiments.report import (
        INDICATOR_HEADS, against_paper, claim, comparison_table, directional, indicator_cells, table, tally, winner,
    )

    lines = ["## Federated against local training (Fig. FL_perf)\n",
             "Federations over all training densities' intersections, one per strategy, against the local runs "
             "of the imitation-learning part. Indicators averaged over the evaluation densities; means ± half "
             "the 95 % interval over the seeds. Figure: `fl_perf.png`.\n"]
    rows = [[label, *indicator_cells(s)] for label, s in result["overall"].items() if s]
    lines += [table(["variant", *INDICATOR_HEADS], rows), "", "Between strategies (Welch, over the seeds):\n"]
    pairs = result["strategy_differences"]
    lines += [comparison_table("a − b", [(pair, mode, by_mode[mode], *pair.split(" − ")) for pair, by_mode in pairs.items()
                                         for mode in MODES]), ""]
    if "density − uniform" in pairs:
        sides = [winner(pairs["density − uniform"]["model"][k], k) for k in INDICATORS]
        lines.append(claim("density-aware outperforms same-proportion (uniform) in all three indicators.", directional(sides),
                           tally(sides, "density", "uniform", "indicators (model alone)") + "."))
    lines += ["", "Federated (density) against each local training (Welch, over the seeds):\n"]
    lines += [comparison_table("local at", [(d, mode, by_mode[mode]) for d, by_mode in result["federated_minus_local"].items()
                                            for mode in MODES], "federated", "local"), ""]
    for mode, by_local in result["discomfort_reduction"].items():
        for d, e in by_local.items():
            lines.append("- " + against_paper(f"Discomfort of federated (density) against local {d} ({mode}), reduction", e,
                                              PAPER_REDUCTION))
    if result["failed"]:
        lines.append(f"\nFailed runs (left out): {', '.join(result['failed'])}.")
    return "\n".join(lines) + "\n"
