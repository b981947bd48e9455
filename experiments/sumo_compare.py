"""DUCF's world and SUMO side by side: the rule, a trained model and model+rule in both, SUMO's own junctions beside.

    python -m experiments.sumo_compare [--model FILE] [--seeds 3] [--seconds 300] [--out docs/measurements/sumo-compare.json]

Why: every DUCF figure comes from DUCF's own world. Driving the same controllers in SUMO (its kinematics,
its vehicles' shapes and its collision detection; vehicle_interactor/sumo_backend.py) shows which results
belong to the controllers and which to DUCF's simplifications, and SUMO's own unsignalised and signalised
junctions (Krauss car following, no DUCF control) put DUCF's control beside what a traffic engineer's
default would do with the same demand.

Every cell runs the same held-out world seeds (101, 102, …, as `ducf eval`), so both simulators see the same
arrival times per seed, at 300, 900, 1500 and 2100 veh/lane/h. Per cell and seed: mean velocity and
discomfort per step (DUCF's metrics, vehicle_interactor/metrics.py), mean delay (travel time from arrival to
passing the last conflict point, minus the free-flow time), collided vehicles (SUMO: as SUMO detects them);
reported as mean ± half the 95 % interval over seeds (experiments/stats.py), collisions summed. Writes one
JSON file (every seed's numbers) and prints a markdown table.
"""

from __future__ import annotations

import argparse
import json
import logging
import math
import sys
import time
from pathlib import Path

import numpy as np

from common.config import load_config
from common.model_file import read_model_message
from common.policy import NumpyPolicy
from common.runtime import event, setup_logging
from experiments.stats import mean_ci
from vehicle_interactor import BASELINE_JUNCTIONS, HELD_OUT_SEED, SUMO_MODES, free_flow_time, run_sumo, with_delays

log = logging.getLogger("ducf.experiments.sumo_compare")
DENSITIES = (300.0, 900.0, 1500.0, 2100.0)
DEFAULT_MODEL = Path("docs/measurements/sumo-global-model.ducf")
MEASURES = ("mean_velocity", "mean_delay", "discomfort_per_step")
KEEP = ("vehicles", "completed", "collided", "waiting", "mean_velocity", "mean_delay", "discomfort_per_step",
        "sumo_collided", "ducf_check_collided", "max_position_error")


def cells() -> list[tuple[str, str]]:
    """(simulator, controller) in table order: each DUCF controller in DUCF's world then in SUMO, then SUMO's
    own junctions."""
    out = []
    for mode in SUMO_MODES:
        out += [("ducf", mode), ("sumo", mode)]
    return out + [("sumo", junction) for junction in BASELINE_JUNCTIONS]


def run_cell(cfg, simulator: str, controller: str, density: float, seeds: list[int], seconds: float, policy) -> list[dict]:
    """Every seed's metrics of one cell (the seeds run as one batch: intersections of one world, or copies of
    the junction in one SUMO)."""
    from vehicle_interactor import World

    if simulator == "ducf":
        world = World(cfg, [density] * len(seeds), seed=seeds, record_trajectory=True)
        world.run(seconds, mode=controller, model=policy)
        rows, _ = with_delays(world.metrics(), world.vehicle_records(), free_flow_time(cfg.world))
    elif controller in SUMO_MODES:
        rows, _ = run_sumo(cfg, [density] * len(seeds), seeds, seconds, mode=controller, model=policy)
    else:
        rows, _ = run_sumo(cfg, [density] * len(seeds), seeds, seconds, junction=controller)
    return [{"seed": s, **{k: _plain(r[k]) for k in KEEP if k in r}} for s, r in zip(seeds, rows)]


def _plain(value):
    return int(value) if isinstance(value, (int, np.integer)) else float(value)


def summary(per_seed: list[dict]) -> dict:
    """Mean and 95 % interval of each measure over seeds; collisions and counts summed."""
    out = {k: mean_ci([r[k] for r in per_seed]).as_dict() for k in MEASURES}
    for k in ("vehicles", "completed", "collided", "waiting", "sumo_collided", "ducf_check_collided"):
        if k in per_seed[0]:
            out[k] = int(sum(r[k] for r in per_seed))
    return out


def _pm(est: dict, digits: int) -> str:
    half = (est["hi"] - est["lo"]) / 2 if est["hi"] is not None and math.isfinite(est["hi"]) else math.nan
    return f"{est['mean']:.{digits}f} ± {half:.{digits}f}" if math.isfinite(half) else f"{est['mean']:.{digits}f}"


CONTROL_NAMES = {"rule": "rule", "model": "model alone", "model+rule": "model+rule", "priority": "SUMO priority (N–S major)",
                 "traffic_light": "SUMO traffic light", "allway_stop": "SUMO all-way stop"}


def table(results: list[dict]) -> str:
    """The markdown table of the README."""
    lines = ["| density | simulator | control | speed (m/s) | delay (s) | collided / vehicles | discomfort/step | "
             "completed | still waiting to enter |",
             "| ---: | --- | --- | ---: | ---: | ---: | ---: | ---: | ---: |"]
    for r in results:
        s = r["summary"]
        lines.append(f"| {r['density']:g} | {'DUCF world' if r['simulator'] == 'ducf' else 'SUMO'} | "
                     f"{CONTROL_NAMES[r['controller']]} | {_pm(s['mean_velocity'], 2)} | {_pm(s['mean_delay'], 2)} | "
                     f"{s['collided']} / {s['vehicles']} | {_pm(s['discomfort_per_step'], 2)} | {s['completed']} | {s['waiting']} |")
    return "\n".join(lines)


def main(argv: list[str] | None = None) -> None:
    from rich.progress import BarColumn, MofNCompleteColumn, Progress, TextColumn, TimeElapsedColumn

    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", type=Path, default=DEFAULT_MODEL, help="a model file (default: %(default)s)")
    parser.add_argument("--densities", default=",".join(f"{d:g}" for d in DENSITIES))
    parser.add_argument("--seeds", type=int, default=3, help="held-out world seeds 101, 102, … per cell")
    parser.add_argument("--seconds", type=float, default=300.0, help="simulated seconds per seed")
    parser.add_argument("--out", type=Path, default=Path("runs/sumo_compare/sumo-compare.json"))
    argv = sys.argv[1:] if argv is None else argv
    args = parser.parse_args(argv)
    setup_logging()
    message = read_model_message(args.model)
    cfg = load_config(None, {"state.features": message.state_features})  # the state the model file was trained on
    policy = NumpyPolicy(message.weights, hidden=cfg.learning.hidden)
    densities = [float(d) for d in args.densities.split(",") if d.strip()]
    seeds = list(range(HELD_OUT_SEED, HELD_OUT_SEED + args.seeds))
    jobs = [(d, sim, ctl) for d in densities for sim, ctl in cells()]
    results, started = [], time.perf_counter()
    with Progress(TextColumn("{task.description}"), BarColumn(), MofNCompleteColumn(), TimeElapsedColumn()) as bar:
        task = bar.add_task("sumo_compare", total=len(jobs))
        for density, simulator, controller in jobs:
            bar.update(task, description=f"{density:g} veh/lane/h, {simulator}, {controller}")
            t0 = time.perf_counter()
            per_seed = run_cell(cfg, simulator, controller, density, seeds, args.seconds, policy)
            results.append({"density": density, "simulator": simulator, "controller": controller,
                            "wall_s": round(time.perf_counter() - t0, 2), "seeds": per_seed, "summary": summary(per_seed)})
            event(log, "cell", density=density, simulator=simulator, controller=controller,
                  collided=results[-1]["summary"]["collided"], vehicles=results[-1]["summary"]["vehicles"])
            bar.advance(task)
    out = {"command": "python -m experiments.sumo_compare " + " ".join(argv),
           "model": str(args.model), "state_features": message.state_features, "seeds": seeds, "seconds": args.seconds,
           "densities": densities, "free_flow_time_s": free_flow_time(cfg.world),
           "wall_s": round(time.perf_counter() - started, 1), "results": results}
    args.out.parent.mkdir(parents=True, exist_ok=True)
    args.out.write_text(json.dumps(out, indent=1) + "\n")
    print(table(results))
    print(f"wrote {args.out} ({out['wall_s']} s)")


if __name__ == "__main__":
    main()
