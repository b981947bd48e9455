"""Vehicle-steps per second: DUCF's full world step against SUMO on the same intersection.

Why: DUCF steps its intersections in numpy batches instead of delegating to a traffic simulator.
This script backs the README's speed claim with a number measured on the reader's own machine:
for each density and batch size it runs DUCF and SUMO (``sumo_scenario.py``: the same junction,
vehicles and seeded demand process) in the same process, alternating repeat by repeat so that
machine load drifts hit both alike, and reports the median over repeats.

The unit is the vehicle-step — one vehicle advanced by one 0.1 s step — so a simulator that holds
more vehicles at once is not penalised for it. Only the stepping loop is timed on either side;
building DUCF's World and SUMO's network are not.

    python benchmarks/bench_step.py                         # 300..2100 veh/h, batches 1 and 16
    python benchmarks/bench_step.py --densities 2100 --batches 16 --repeats 5 --json out.json
    python benchmarks/bench_step.py --sumo-only             # while DUCF's world is unavailable
    python benchmarks/bench_step.py --profile               # where DUCF's time goes, 16 × 2100
    python benchmarks/bench_step.py --engine numpy          # DUCF's numpy reference step instead
    python benchmarks/bench_step.py --quick                 # a smoke run (tests/integration/test_benchmarks_quick.py)

Caveat for readers of the numbers: DUCF's step runs its conflict-resolving rule for every vehicle;
SUMO runs an ``unregulated`` junction (no right-of-way work at all, see sumo_scenario.py), so the
work per vehicle-step is, if anything, larger on the DUCF side. SUMO counts every vehicle in its
network (150 m approach + 50 m exit leg); DUCF counts the vehicles it controls.
"""

from __future__ import annotations

import argparse
import cProfile
import io
import json
import platform
import pstats
import statistics
import sys
import time
from pathlib import Path

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))  # sumo_scenario
sys.path.insert(0, str(HERE.parent))  # common, vehicle_interactor, when DUCF is not pip-installed

from sumo_scenario import run_sumo  # noqa: E402

DEFAULT_DENSITIES = "300,600,900,1200,1500,1800,2100"


# --- DUCF side -------------------------------------------------------------------------------------
def make_world(density: float, seed: int, batch: int, engine: str = "compiled"):
    """A World of ``batch`` intersections at ``density`` veh/h per approach (imported lazily so that
    ``--sumo-only`` works before vehicle_interactor/world.py exists)."""
    from common.config import load_config
    from vehicle_interactor import World

    cfg = load_config()
    return World(cfg, densities=[float(density)] * batch, seed=seed, engine=engine), cfg.world.dt


def run_ducf(density: float, duration_s: float, seed: int, batch: int = 1, engine: str = "compiled") -> dict:
    """Step DUCF's world for ``duration_s`` simulated seconds in "rule" mode; time the loop only."""
    world, dt = make_world(density, seed, batch, engine)
    steps = int(round(duration_s / dt))
    step = world.step
    before = world.vehicle_steps
    t0 = time.perf_counter()
    for _ in range(steps):
        step(mode="rule", want_experience=True)  # the full step: the state of every vehicle too
    wall = time.perf_counter() - t0
    return {"vehicle_steps": int(world.vehicle_steps - before), "wall_s": wall, "steps": steps}


def warm_up_ducf(batch: int, engine: str = "compiled") -> None:
    """One short untimed run, so imports, allocator growth and any first-call compilation are not
    charged to the first measured repeat."""
    run_ducf(2100.0, 2.0, seed=0, batch=batch, engine=engine)


# --- measuring -------------------------------------------------------------------------------------
def rate(result: dict) -> float:
    """Vehicle-steps per wall second of one run."""
    return result["vehicle_steps"] / result["wall_s"] if result["wall_s"] > 0 else float("nan")


def median_or_none(values: list[float]) -> float | None:
    return statistics.median(values) if values else None


def measure(
    density: float, batch: int, duration: float, repeats: int, seed: int, sides: tuple[str, ...], engine: str = "compiled"
) -> dict:
    """Alternate DUCF and SUMO ``repeats`` times (seed, seed+1, …) and keep every raw run."""
    runs: dict[str, list[dict]] = {side: [] for side in sides}
    for r in range(repeats):
        if "ducf" in sides:
            runs["ducf"].append(run_ducf(density, duration, seed + r, batch, engine))
        if "sumo" in sides:
            runs["sumo"].append(run_sumo(density, duration, seed + r, n_junctions=batch))
    ducf = median_or_none([rate(x) for x in runs.get("ducf", [])])
    sumo = median_or_none([rate(x) for x in runs.get("sumo", [])])
    return {
        "density": density,
        "batch": batch,
        "ducf_vsps": ducf,
        "sumo_vsps": sumo,
        "ratio": ducf / sumo if ducf and sumo else None,
        "runs": runs,
    }


# --- output ----------------------------------------------------------------------------------------
def _fmt(x: float | None, spec: str) -> str:
    return "—" if x is None else format(x, spec)


def print_header() -> None:
    print(f"{'density':>8} {'batch':>5} {'DUCF veh-steps/s':>17} {'SUMO veh-steps/s':>17} {'DUCF/SUMO':>10}")


def print_row(row: dict) -> None:
    print(
        f"{row['density']:>8.0f} {row['batch']:>5d} {_fmt(row['ducf_vsps'], ',.0f'):>17} "
        f"{_fmt(row['sumo_vsps'], ',.0f'):>17} {_fmt(row['ratio'], '.2f'):>10}",
        flush=True,
    )


def machine_info() -> dict:
    """Enough context to tell whose machine a JSON file came from."""
    info = {"python": platform.python_version(), "platform": platform.platform(), "processor": platform.processor()}
    try:
        import sumo

        info["sumo_home"] = sumo.SUMO_HOME
        from importlib.metadata import version

        info["eclipse_sumo"] = version("eclipse-sumo")
    except Exception:  # informational only
        pass
    return info


# --- profiling -------------------------------------------------------------------------------------
def profile_ducf(
    duration: float, seed: int, density: float = 2100.0, batch: int = 16, top: int = 15, engine: str = "compiled"
) -> str:
    """cProfile of the stepping loop only (World construction excluded), top functions by cumulative time."""
    warm_up_ducf(batch, engine)
    world, dt = make_world(density, seed, batch, engine)
    steps = int(round(duration / dt))
    profiler = cProfile.Profile()
    profiler.enable()
    for _ in range(steps):
        world.step(mode="rule", want_experience=True)
    profiler.disable()
    out = io.StringIO()
    pstats.Stats(profiler, stream=out).sort_stats("cumulative").print_stats(top)
    return out.getvalue()


# --- command line ----------------------------------------------------------------------------------
def parse_args(argv: list[str] | None = None) -> argparse.Namespace:
    p = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds per run (default 60)")
    p.add_argument("--densities", default=DEFAULT_DENSITIES, help="veh/h per approach, comma-separated")
    p.add_argument("--batches", default="1,16", help="intersections per run, comma-separated")
    p.add_argument("--repeats", type=int, default=3, help="runs per cell; the median is reported")
    p.add_argument("--seed", type=int, default=1, help="repeat r uses seed + r on both sides")
    p.add_argument("--json", type=Path, help="also write every raw run here")
    side = p.add_mutually_exclusive_group()
    side.add_argument("--sumo-only", action="store_true", help="skip DUCF")
    side.add_argument("--ducf-only", action="store_true", help="skip SUMO")
    p.add_argument("--profile", action="store_true", help="profile DUCF at 16 × 2100 veh/h and exit")
    p.add_argument("--engine", choices=("compiled", "numpy"), default="compiled", help="DUCF's world engine (default compiled)")
    p.add_argument("--quick", action="store_true", help="2100 veh/h, batch 1, 5 s, one repeat: a smoke run, not a measurement")
    args = p.parse_args(argv)
    if args.quick:
        args.densities, args.batches, args.duration, args.repeats = "2100", "1", 5.0, 1
    return args


def main(argv: list[str] | None = None) -> int:
    args = parse_args(argv)
    if args.profile:
        print(f"DUCF world.step(mode='rule'), {args.engine} engine, 16 intersections × 2100 veh/h, {args.duration:g} s simulated")
        print(profile_ducf(args.duration, args.seed, engine=args.engine))
        return 0
    densities = [float(x) for x in args.densities.split(",") if x.strip()]
    batches = [int(x) for x in args.batches.split(",") if x.strip()]
    sides = ("sumo",) if args.sumo_only else ("ducf",) if args.ducf_only else ("ducf", "sumo")

    print(f"duration {args.duration:g} s simulated, dt 0.1 s, median of {args.repeats} repeat(s), DUCF engine {args.engine}")
    print_header()
    rows = []
    for batch in batches:
        if "ducf" in sides:
            warm_up_ducf(batch, args.engine)
        for density in densities:
            row = measure(density, batch, args.duration, args.repeats, args.seed, sides, args.engine)
            print_row(row)
            rows.append(row)

    if args.json:
        payload = {"args": {k: str(v) for k, v in vars(args).items()}, "machine": machine_info(), "rows": rows}
        args.json.write_text(json.dumps(payload, indent=2))
        print(f"wrote {args.json}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
