"""The rule's figures: collisions, mean velocity and discomfort of `default` and `paper` per density.

    python -m experiments.rule_sweep --seeds 20 --duration 300 [--out runs/rule_sweep]

Each density runs its seeds as one batch of intersections. Prints a table; writes JSON and a PNG.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from common.config import load_config
from vehicle_interactor.world import World

log = logging.getLogger("ducf.experiments.rule_sweep")
DENSITIES = (300, 600, 900, 1200, 1500, 1800, 2100)
FIGURES = ("collision_ratio", "mean_velocity", "discomfort_per_step", "discomfort_sum")


def sweep(variant: str, seeds: int, duration: float, extra: dict | None = None) -> list[dict]:
    cfg = load_config(overrides={"rule.variant": variant, **(extra or {})})
    rows = []
    for density in DENSITIES:
        runs = World(cfg, [float(density)] * seeds, seed=list(range(1, seeds + 1))).run(duration)
        row = {"variant": variant, "density": density, "seeds": seeds, "duration": duration}
        row["vehicles"] = int(sum(r["vehicles"] for r in runs))
        row["collided"] = int(sum(r["collided"] for r in runs))
        for key in FIGURES:
            row[key] = float(np.mean([r[key] for r in runs]))
        log.info("sweep %s", json.dumps(row))
        rows.append(row)
    return rows


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, axes = plt.subplots(1, 3, figsize=(13, 3.6))
    for variant in sorted({r["variant"] for r in rows}):
        sel = [r for r in rows if r["variant"] == variant]
        x = [r["density"] for r in sel]
        for ax, key in zip(axes, ("collision_ratio", "discomfort_per_step", "mean_velocity")):
            ax.plot(x, [r[key] for r in sel], marker="o", label=variant)
            ax.set_xlabel("density (veh/lane/hour)")
            ax.set_title(key)
    axes[0].legend()
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seeds", type=int, default=20)
    parser.add_argument("--duration", type=float, default=300.0)
    parser.add_argument("--out", type=Path, default=Path("runs/rule_sweep"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    rows = sweep("default", args.seeds, args.duration) + sweep("paper", args.seeds, args.duration)
    rows += [dict(r, variant="paper+filter") for r in sweep("paper", args.seeds, args.duration, {"rule.arrival_time_filter": 0.5})]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "rule_sweep.json").write_text(json.dumps(rows, indent=1))
    plot(rows, args.out / "rule_sweep.png")
    print(f"{'variant':<13}{'density':>8}{'vehicles':>9}{'collided':>9}{'coll.ratio':>11}{'v_mean':>8}{'disc/step':>10}{'disc_sum':>10}")
    for r in rows:
        print(
            f"{r['variant']:<13}{r['density']:>8}{r['vehicles']:>9}{r['collided']:>9}{r['collision_ratio']:>11.4f}"
            f"{r['mean_velocity']:>8.2f}{r['discomfort_per_step']:>10.2f}{r['discomfort_sum']:>10.1f}"
        )
    print(f"wrote {args.out / 'rule_sweep.json'} and {args.out / 'rule_sweep.png'}")


if __name__ == "__main__":
    main()
