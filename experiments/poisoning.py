"""What one Byzantine trainer does to each aggregation strategy (README "Reliability").

    python -m experiments.poisoning [--rounds 5] [--out runs/poisoning]

For every attack (none, `sign_flip`: it returns −w, `scale100`: 100·w, `density_lie`: the global model
unchanged, claiming 10,000 veh/lane/hour) and every strategy (`density`, `median`, `trimmed_mean`,
and `density` with an update norm bound), one `ducf up` over the four honest intersections runs while
`ducf chaos --poison …` takes part in every round as a fifth trainer. The final global model is scored
by its imitation error on held-out rule experience (MSE to the rule's action over all four
densities) and driven at each density in `model+rule` mode.
"""

from __future__ import annotations

import argparse
import json
import logging
import subprocess
import sys
import threading
from pathlib import Path

import numpy as np

from common.codec import wire_to_arrays
from common.model_file import read_model_message
from common.zenoh_session import free_tcp_port
from deploy.launcher import DEFAULT_INTERSECTIONS, run_up
from deploy.watcher import TrafficWatcher
from experiments.quality import model_quality

log = logging.getLogger("ducf.experiments.poisoning")
ATTACKS = {"none": None, "sign_flip": 2100.0, "scale100": 2100.0, "density_lie": 10_000.0}
STRATEGIES = {"density": [], "median": ["federation.strategy=median"], "trimmed_mean": ["federation.strategy=trimmed_mean"],
              "density+bound": ["federation.update_norm_bound=4.0"]}


def run_variant(out: Path, attack: str, strategy: str, rounds: int, evaluate_seconds: float) -> dict:
    port = free_tcp_port()
    watcher = TrafficWatcher()
    attacker: dict = {}

    def attack_thread() -> None:
        argv = [sys.executable, "-m", "deploy.cli", "chaos", "--connect", f"tcp/127.0.0.1:{port}", "--poison", attack,
                "--intersection", "Z", "--density", f"{ATTACKS[attack]:g}", "--seconds", "900"]
        attacker["process"] = subprocess.Popen(argv, stdout=subprocess.PIPE, stderr=subprocess.DEVNULL, text=True)

    if ATTACKS[attack] is not None:
        threading.Thread(target=attack_thread, daemon=True).start()
    try:
        # a Byzantine trainer holds a valid key (a compromised trainer): signatures cannot stop it, and the
        # attacker here has none, so the run goes without them and the strategies alone are measured
        summary = run_up(list(DEFAULT_INTERSECTIONS), out, [*STRATEGIES[strategy], f"federation.rounds={rounds}"], port=port,
                         evaluate_seconds=evaluate_seconds, evaluate_seeds=2, progress=False, watcher=watcher, signing=False)
    finally:
        if "process" in attacker:
            attacker["process"].terminate()
            attacker["process"].wait(30)
    final = read_model_message(summary["global_model"])  # the aggregator's checkpoint, not the wire
    gammas_z = [dict(zip(r["intersections"], r["gammas"])).get("Z") for r in summary["rounds"]]
    return {
        "attack": attack, "strategy": strategy, "rounds": len({r["round"] for r in summary["rounds"]}),
        "rounds_with_attacker": sum(g is not None for g in gammas_z),
        **model_quality(summary, final.weights, [d for _, d in DEFAULT_INTERSECTIONS]),
        "max_abs_weight": float(max(np.abs(a).max() for a in wire_to_arrays(final.weights).values())),
        "clipped": sum(len(r.get("clipped", [])) for r in summary["rounds"]),
        "honest_update_norms": [r.get("update_norms", {}) for r in summary["rounds"]],
        "wall_s": summary["wall_s"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--evaluate-seconds", type=float, default=60.0)
    parser.add_argument("--attacks", default=",".join(ATTACKS))
    parser.add_argument("--strategies", default=",".join(STRATEGIES))
    parser.add_argument("--out", type=Path, default=Path("runs/poisoning"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    rows = []
    for attack in args.attacks.split(","):
        for strategy in args.strategies.split(","):
            row = run_variant(args.out / f"{attack}-{strategy}", attack, strategy, args.rounds, args.evaluate_seconds)
            rows.append(row)
            print(json.dumps({k: v for k, v in row.items() if k != "honest_update_norms"}), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "poisoning.json").write_text(json.dumps(rows, indent=1))
    print("\n| attack | strategy | rounds (with attacker) | imitation MSE | max abs w | model+rule collided / vehicles | disc/step (rule) |")
    print("| --- | --- | ---: | ---: | ---: | ---: | ---: |")
    for r in rows:
        print(f"| {r['attack']} | {r['strategy']} | {r['rounds']} ({r['rounds_with_attacker']}) | {r['imitation_mse']:.4f} | "
              f"{r['max_abs_weight']:.1f} | {r['model_rule_collided']} / {r['model_rule_vehicles']} | "
              f"{r['model_rule_disc']:.2f} ({r['rule_disc']:.2f}) |")
    print(f"wrote {args.out / 'poisoning.json'}")


if __name__ == "__main__":
    main()
