"""Loss-aware experience selection (paper Section IV, Fig. save_ratio, Table save_perf): for each discard
factor p, one full `ducf up` run over real processes; the communication saving (experiences not
uploaded / generated, counted by the vehicles and checked against what the trainers stored), the
training loss per round, and the final model's driving.

    python -m experiments.discard_sweep [--p 0,0.01,0.02,0.05,0.1] [--rounds 10] [--out runs/discard_sweep]
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from deploy.launcher import DEFAULT_INTERSECTIONS, run_up

log = logging.getLogger("ducf.experiments.discard_sweep")


def one_run(p: float, rounds: int, out: Path, evaluate_seconds: float) -> dict:
    summary = run_up(list(DEFAULT_INTERSECTIONS), out / f"p{p:g}", [f"learning.discard_factor={p}", f"federation.rounds={rounds}"],
                     evaluate_seconds=evaluate_seconds, evaluate_seeds=3, progress=False)
    xs = summary["intersections"].values()
    generated, uploaded = sum(x["generated"] for x in xs), sum(x["uploaded"] for x in xs)
    per_round = np.array([[loss for _, loss in x["train_loss"]] for x in xs])
    row = {
        "p": p,
        "generated": generated,
        "uploaded": uploaded,
        "stored": sum(x["stored"] for x in xs),
        "saving": (generated - uploaded) / generated if generated else 0.0,
        "experience_bytes": summary["by_kind"].get("experience", {}).get("bytes", 0),
        "loss_per_round": per_round.mean(axis=0).tolist(),
        "wall_s": summary["wall_s"],
    }
    for mode in ("model+rule", "model"):
        ev = [r for r in summary.get("evaluation", []) if r["mode"] == mode]
        row[f"{mode}_collision_ratio"] = float(np.mean([r["collision_ratio"] for r in ev])) if ev else None
        row[f"{mode}_discomfort_per_step"] = float(np.mean([r["discomfort_per_step"] for r in ev])) if ev else None
        row[f"{mode}_mean_velocity"] = float(np.mean([r["mean_velocity"] for r in ev])) if ev else None
    log.info("discard_sweep %s", json.dumps(row))
    return row


def plot(rows: list[dict], path: Path) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (ax1, ax2) = plt.subplots(1, 2, figsize=(11, 3.8))
    for r in rows:
        ax1.plot(range(len(r["loss_per_round"])), r["loss_per_round"], marker="o", label=f"p = {r['p']:g}")
    ax1.set_yscale("log")
    ax1.set_xlabel("round")
    ax1.set_title("mean training loss")
    ax1.legend()
    ax2.bar([f"{r['p']:g}" for r in rows], [100 * r["saving"] for r in rows])
    ax2.set_xlabel("discard factor p")
    ax2.set_title("communication saving VI→ET (%)")
    fig.tight_layout()
    fig.savefig(path, dpi=110)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--p", default="0,0.01,0.02,0.05,0.1")
    parser.add_argument("--rounds", type=int, default=10)
    parser.add_argument("--evaluate-seconds", type=float, default=120.0)
    parser.add_argument("--out", type=Path, default=Path("runs/discard_sweep"))
    args = parser.parse_args()
    logging.basicConfig(level=logging.INFO, format="%(asctime)s %(name)s %(message)s")
    rows = [one_run(float(p), args.rounds, args.out, args.evaluate_seconds) for p in args.p.split(",")]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "discard_sweep.json").write_text(json.dumps(rows, indent=1))
    plot(rows, args.out / "discard_sweep.png")
    print(f"{'p':>6}{'generated':>11}{'uploaded':>10}{'saving':>8}{'loss r0':>9}{'loss last':>10}{'M+R coll':>9}{'M+R disc':>9}{'M coll':>8}")
    for r in rows:
        print(f"{r['p']:>6g}{r['generated']:>11}{r['uploaded']:>10}{r['saving']:>8.2%}{r['loss_per_round'][0]:>9.4f}"
              f"{r['loss_per_round'][-1]:>10.4f}{r['model+rule_collision_ratio']:>9.4f}{r['model+rule_discomfort_per_step']:>9.2f}"
              f"{r['model_collision_ratio']:>8.3f}")
    print(f"wrote {args.out / 'discard_sweep.json'} and {args.out / 'discard_sweep.png'}")


if __name__ == "__main__":
    main()
