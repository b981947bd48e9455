"""Faults and attacks on a running `ducf up`, one row each (README "Reliability").

    python -m experiments.faults [--rounds 5] [--out runs/faults]

Scenarios, each a full `ducf up` over the four default intersections:
- ``none``: the baseline;
- ``chaos``: `ducf chaos` (a separate process) republishes 3,000 hostile copies of live traffic at
  300 a second — valid-looking extremes and garbage — on every DUCF key it sees, from round 0 on;
- ``limits``: `ducf chaos --limit-share 1` sends 400 attacks on the limits before decoding at 40 a second
  (payloads over their kind's cap, msgpack bombs, 60 kB ids, forged and replayed models, versions of
  2⁴⁰) on every DUCF key it sees;
- ``kill-vehicle-D``, ``kill-trainer-D``, ``kill-aggregator``: that tier is SIGKILLed once, half-way
  through round 1, and the launcher's supervisor restarts it.
For each: rounds completed, restarts, refusals counted (all tiers), experience stored, each tier's peak
resident memory, the stores' size on disk, and the final global model's quality — its imitation MSE on held-out rule experience and its `model+rule` driving.
"""

from __future__ import annotations

import argparse
import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

from common.model_file import read_model_message
from common.zenoh_session import free_tcp_port
from deploy.launcher import DEFAULT_INTERSECTIONS, run_up
from deploy.watcher import TrafficWatcher
from experiments.quality import model_quality

SCENARIOS = ("none", "chaos", "limits", "kill-vehicle-D", "kill-trainer-D", "kill-aggregator")
CHAOS_ARGS = {"chaos": ["--count", "3000", "--seconds", "60", "--rate", "300", "--seed", "1"],
              "limits": ["--count", "400", "--seconds", "60", "--rate", "40", "--seed", "1", "--limit-share", "1"]}


def run_scenario(out: Path, scenario: str, rounds: int, evaluate_seconds: float) -> dict:
    port, watcher, pids = free_tcp_port(), TrafficWatcher(), {}
    chaos: dict = {}
    stop = threading.Event()

    def attack() -> None:
        while not stop.is_set() and watcher.messages.get("VI->ET", 0) < 500:
            time.sleep(0.1)
        chaos["run"] = subprocess.run(
            [sys.executable, "-m", "deploy.cli", "chaos", "--connect", f"tcp/127.0.0.1:{port}", *CHAOS_ARGS[scenario]],
            capture_output=True, text=True, timeout=300)

    def kill(victim: str) -> None:
        while not stop.is_set() and len(watcher.rounds_seen()) < 1:
            time.sleep(0.05)
        time.sleep(2.0)  # into round 1
        if not stop.is_set():
            os.kill(pids[victim], signal.SIGKILL)
            chaos["killed"] = victim

    attacker = threading.Thread(target=attack, daemon=True)
    if scenario in CHAOS_ARGS:
        attacker.start()
    elif scenario.startswith("kill-"):
        threading.Thread(target=kill, args=(scenario.removeprefix("kill-"),), daemon=True).start()
    try:
        summary = run_up(list(DEFAULT_INTERSECTIONS), out, [f"federation.rounds={rounds}"], port=port,
                         evaluate_seconds=evaluate_seconds, evaluate_seeds=3, progress=False, watcher=watcher,
                         on_tier_start=lambda name, pid: pids.__setitem__(name, pid))
    finally:
        stop.set()
    if attacker.is_alive():
        attacker.join(120)
    final = read_model_message(summary["global_model"])  # the aggregator's checkpoint, not the wire
    refusals = {tier: sum(c.values()) for tier, c in summary["refusals"].items()}
    sent = chaos["run"].stdout.strip() if "run" in chaos else ""
    return {
        "scenario": scenario, "rounds_completed": summary["rounds_completed"], "rounds": rounds,
        "restarts": {t: r["restarts"] for t, r in summary["tiers"].items() if r["restarts"]},
        "exit_codes": summary["exit_codes"], "chaos_sent": sent, "refusals": refusals,
        "refusals_by_reason": summary["refusals"],
        "stored": sum(s["stored"] for s in summary["intersections"].values()),
        "store_mb": round(sum(f.stat().st_size for f in (out / "experience").glob("*.sqlite*")) / 1e6, 1),
        "peak_rss_mb": {t: r.get("peak_rss_mb") for t, r in summary["tiers"].items()},
        **model_quality(summary, final.weights, [d for _, d in DEFAULT_INTERSECTIONS]),
        "wall_s": summary["wall_s"],
    }


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--rounds", type=int, default=5)
    parser.add_argument("--evaluate-seconds", type=float, default=60.0)
    parser.add_argument("--scenarios", default=",".join(SCENARIOS))
    parser.add_argument("--out", type=Path, default=Path("runs/faults"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.WARNING, format="%(asctime)s %(name)s %(message)s")
    rows = []
    for scenario in args.scenarios.split(","):
        row = run_scenario(args.out / scenario, scenario, args.rounds, args.evaluate_seconds)
        rows.append(row)
        print(json.dumps(row), flush=True)
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "faults.json").write_text(json.dumps(rows, indent=1))
    print("\n| scenario | rounds | restarts | refusals counted | stored | store MB | peak RSS MB (VI / ET / CA, max) | imitation MSE | "
          "model+rule collided / vehicles, disc/step |")
    print("| --- | ---: | --- | ---: | ---: | ---: | --- | ---: | ---: |")
    for r in rows:
        restarts = ", ".join(f"{t} ×{n}" for t, n in r["restarts"].items()) or "—"
        rss = r["peak_rss_mb"]
        peak = " / ".join(f"{max((v for t, v in rss.items() if t.startswith(p) and v), default=0):.0f}" for p in ("vehicle", "trainer", "aggregator"))
        print(f"| {r['scenario']} | {r['rounds_completed']}/{r['rounds']} | {restarts} | {sum(r['refusals'].values()):,} | "
              f"{r['stored']:,} | {r['store_mb']} | {peak} | {r['imitation_mse']:.4f} | {r['model_rule_collided']} / {r['model_rule_vehicles']}, "
              f"{r['model_rule_disc']:.2f} |")
    print(f"wrote {args.out / 'faults.json'}")


if __name__ == "__main__":
    main()
