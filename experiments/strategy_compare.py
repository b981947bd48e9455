"""Density-aware against same-proportion aggregation and local training (paper Fig. FL_perf).

    python -m experiments.strategy_compare [--rounds 10] [--out runs/strategy_compare]

Runs `ducf up` for the strategies `density` (1:3:5:7), `uniform` and `samples` over the four
intersections, and a local training at 300 and at 2100 veh/lane/hour alone; every final model is
evaluated at all four densities in `model` and `model+rule` modes (3 seeds × 120 s each).
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from deploy.launcher import DEFAULT_INTERSECTIONS, run_up

log = logging.getLogger("ducf.experiments.strategy_compare")
DENSITIES = [d for _, d in DEFAULT_INTERSECTIONS]


def variants() -> list[tuple[str, list[tuple[str, float]], list[str]]]:
    fed = [(f"federated-{s}", list(DEFAULT_INTERSECTIONS), [f"federation.strategy={s}"]) for s in ("density", "uniform", "samples")]
    local = [(f"local-{int(d)}", [(x, d)], []) for x, d in (DEFAULT_INTERSECTIONS[0], DEFAULT_INTERSECTIONS[-1])]
    return fed + local


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--evaluate-seconds", type=float, default=120.0)
    parser.add_argument("--out", type=Path, default=Path("runs/strategy_compare"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    rows = []
    for name, intersections, sets in variants():
        summary = run_up(intersections, args.out / name, [*sets, f"federation.rounds={args.rounds}"],
                         evaluate_seconds=args.evaluate_seconds, evaluate_densities=DENSITIES, progress=False)
        for r in summary["evaluation"]:
            rows.append({"variant": name, **r})
        log.info("strategy_compare %s", json.dumps({"variant": name, "wall_s": summary["wall_s"]}))
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "strategy_compare.json").write_text(json.dumps(rows, indent=1))
    print(f"{'variant':<20}{'mode':<12}" + "".join(f"{'coll@' + str(int(d)):>10}{'disc@' + str(int(d)):>10}" for d in DENSITIES) + f"{'mean disc':>10}")
    for name, *_ in variants():
        for mode in ("model", "model+rule"):
            sel = {r["density"]: r for r in rows if r["variant"] == name and r["mode"] == mode}
            cells = "".join(f"{sel[d]['collision_ratio']:>10.3f}{sel[d]['discomfort_per_step']:>10.2f}" for d in DENSITIES)
            print(f"{name:<20}{mode:<12}{cells}{np.mean([sel[d]['discomfort_per_step'] for d in DENSITIES]):>10.2f}")
    rule = {r["density"]: r for r in rows if r["variant"] == "federated-density" and r["mode"] == "rule"}
    print(f"{'rule':<20}{'rule':<12}" + "".join(f"{rule[d]['collision_ratio']:>10.3f}{rule[d]['discomfort_per_step']:>10.2f}" for d in DENSITIES))
    print(f"wrote {args.out / 'strategy_compare.json'}")


if __name__ == "__main__":
    main()
