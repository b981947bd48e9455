"""The rule's figures: collisions, mean velocity and discomfort of `default` and `paper` per density.

    python -m experiments.rule_sweep --seeds 20 --duration 300 [--out runs/rule_sweep]
    ducf experiment rule                      # the same sweep as a part of report.md, with intervals

Each density runs its seeds (world seeds 1 … N) as one batch of intersections. Prints a table; writes
JSON and a PNG. As the `rule` part of `ducf experiment` (`run`, `figures`, `report`), every figure is
also a mean over the seeds with its 95 % interval.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from common.config import load_config
from experiments.runs import INDICATORS
from experiments.stats import mean_ci
from vehicle_interactor import World

log = logging.getLogger("ducf.experiments.rule_sweep")
DENSITIES = (300, 600, 900, 1200, 1500, 1800, 2100)
FIGURES = ("collision_ratio", "mean_velocity", "discomfort_per_step", "discomfort_sum")


def sweep(variant: str, seeds: int, duration: float, extra: dict | None = None, densities=DENSITIES) -> list[dict]:
    cfg = load_config(overrides={"rule.variant": variant, **(extra or {})})
    rows = []
    for density in densities:
        runs = World(cfg, [float(density)] * seeds, seed=list(range(1, seeds + 1))).run(duration)
        row = {"variant": variant, "density": density, "seeds": seeds, "duration": duration}
        row["vehicles"] = int(sum(r["vehicles"] for r in runs))
        row["collided"] = int(sum(r["collided"] for r in runs))
        for key in FIGURES:
            row[key] = float(np.mean([r[key] for r in runs]))
        log.info("sweep %s", json.dumps(row))
        row["per_seed"] = {key: [float(r[key]) for r in runs] for key in FIGURES}
        rows.append(row)
    return rows


# label → (rule.variant, other overrides); paper+filter: the paper's rule with the authors' 0.5 s filter
VARIANTS = {"default": ("default", {}), "paper": ("paper", {}), "paper+filter": ("paper", {"rule.arrival_time_filter": 0.5})}


def all_variants(seeds: int, duration: float, densities=DENSITIES) -> list[dict]:
    """The sweep of every variant, each row labelled with it."""
    return [dict(r, variant=label) for label, (variant, extra) in VARIANTS.items()
            for r in sweep(variant, seeds, duration, extra, densities)]


# ----------------------------------------------------------------------------- the `rule` part of ducf experiment
def specs(profile) -> list:
    return []  # no training


def run(runner) -> dict:
    p = runner.profile
    return result_of(all_variants(p.rule_seeds, p.rule_seconds, p.eval_densities), p.eval_densities, p.rule_seeds, p.rule_seconds)


def result_of(rows: list[dict], densities, seeds: int, seconds: float) -> dict:
    """The sweep's rows and, per variant, each indicator's mean and interval over the seeds per density."""
    perf = {label: {"rule": {key: [mean_ci(r["per_seed"][key]).as_dict() for r in rows if r["variant"] == label]
                             for key in INDICATORS}} for label in VARIANTS}
    return {"densities": [float(d) for d in densities], "seeds": seeds, "seconds": seconds, "rows": rows, "perf": perf}


def figures(result: dict, out: Path, name: str = "rule.png") -> list[str]:
    from experiments.plots import performance_figure

    performance_figure(out / name, "the rule (Section III-C), world seeds 1 … N", result["densities"],
                       result["perf"], None, ("rule",))
    return [name]


def report(result: dict) -> str:
    from experiments.report import claim, fmt, table

    rows = result["rows"]
    lines = [f"## The rule\n\n{result['seeds']} world seeds × {result['seconds']:g} s per density "
             "(`python -m experiments.rule_sweep` runs the same sweep). Means ± half the 95 % interval over the seeds.\n"]
    by = {(r["variant"], r["density"]): r for r in rows}
    body = []
    for i, d in enumerate(result["densities"]):
        cells = [f"{d:g}"]
        for label in VARIANTS:
            r, est = by[(label, d)], result["perf"][label]["rule"]
            cells += [f"{r['collided']} / {r['vehicles']}", fmt(est["mean_velocity"][i], 2), fmt(est["discomfort_per_step"][i], 2)]
        body.append(cells)
    heads = ["density"] + [f"{label}: {h}" for label in VARIANTS for h in ("collided / vehicles", "v (m/s)", "disc/step")]
    lines += [table(heads, body), ""]
    for label in VARIANTS:
        collided = [r for r in rows if r["variant"] == label and r["collided"]]
        total = sum(r["vehicles"] for r in rows if r["variant"] == label)
        evidence = (f"0 collisions at every density ({total} vehicles)." if not collided else
                    "collisions at " + ", ".join(f"{r['density']:g} ({r['collided']} / {r['vehicles']})" for r in collided) + ".")
        lines.append(claim(f"the rules achieve collision avoidance (`{label}`).", not collided, evidence))
    return "\n".join(lines) + "\n"


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--out", type=Path, default=Path("runs/rule_sweep"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    rows = all_variants(args.seeds, args.duration)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "rule_sweep.json").write_text(json.dumps(rows, indent=1))
    figures(result_of(rows, DENSITIES, args.seeds, args.duration), args.out, "rule_sweep.png")
    print(f"{'variant':<13}{'density':>8}{'vehicles':>9}{'collided':>9}{'coll.ratio':>11}{'v_mean':>8}{'disc/step':>10}{'disc_sum':>10}")
    for r in rows:
        print(
            f"{r['variant']:<13}{r['density']:>8}{r['vehicles']:>9}{r['collided']:>9}{r['collision_ratio']:>11.4f}"
            f"{r['mean_velocity']:>8.2f}{r['discomfort_per_step']:>10.2f}{r['discomfort_sum']:>10.1f}"
        )
    print(f"wrote {args.out / 'rule_sweep.json'} and {args.out / 'rule_sweep.png'}")


if __name__ == "__main__":
    main()
