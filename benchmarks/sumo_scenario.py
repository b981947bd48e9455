"""DUCF's intersection rebuilt in SUMO, run headless, timed: the reference side of ``bench_step.py``.

Why this exists: the README compares how fast DUCF's batched world steps against an established
microscopic simulator on the *same* scenario. "Same" means:

* one 4-way junction, one lane per approach, straight movements only (N→S, S→N, E→W, W→E);
  each approach is 150 m from its entry to the junction centre, followed by an exit leg (50 m);
* vehicles 2 m long, minGap 0.5 m, 13 m/s top speed, ±3 m/s², no driver imperfection (sigma 0),
  entering at 10 m/s; step 0.1 s;
* per approach a Poisson arrival process with DUCF's 1 s headway floor,
  inter-arrival = max(Exp(λ), 1 s), λ = density / 3600 per second. The departures are drawn here
  with numpy and written as explicit ``<vehicle depart=…>`` entries (not ``<flow period="exp(λ)">``)
  so that the floor applies and both simulators see the same demand process, seeded.

Junction type: ``unregulated``. SUMO's other choices for a junction without signals all make
vehicles yield or stop for each other (``priority`` needs a major road, ``right_before_left`` and
``allway_stop`` make vehicles brake, wait and negotiate at the stop line). ``unregulated`` gives
every link the major state "M": vehicles never wait at the junction and SUMO does no right-of-way
work, so what is timed is car following, insertion and movement — the plain kinematic core of a
microsimulator, the least SUMO can do per vehicle-step. (SUMO does not check collisions inside
junctions by default, so crossing streams simply pass through each other.) DUCF, by contrast, runs
its conflict-resolving rule every step, so the comparison is conservative for DUCF.

For ``n_junctions > 1`` the network holds that many disconnected copies of the junction, 1 km
apart, in ONE SUMO instance — the analogue of DUCF stepping a batch of intersections together.

Network building (netconvert, XML) is not timed; ``wall_s`` covers the ``simulationStep`` loop only.
"""

from __future__ import annotations

import sys
import tempfile
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parent.parent))  # vehicle_interactor, when DUCF is not pip-installed

from vehicle_interactor import APPROACHES, NetworkSpec, sumo_tool  # noqa: E402
from vehicle_interactor import build_network as _build_network  # noqa: E402

# --- the scenario's constants (mirroring common/config.py's WorldParams defaults) -----------------
APPROACH_LENGTH = 150.0  # m, entry to junction centre
EXIT_LENGTH = 50.0  # m, junction centre to the end of the exit leg
# m, lane centre line to the road's axis: the network the README's figures were measured on (a 3.2 m lane
# spread to the right of a line 1.6 m off the axis); DUCF's world has 5 m, which SUMO's car following at an
# unregulated junction cannot tell apart (vehicle_interactor/sumo_backend.py uses 5 m)
LANE_OFFSET = 3.2
DT = 0.1  # s
HEADWAY_FLOOR = 1.0  # s
JUNCTION_TYPE = "unregulated"

VTYPE = dict(
    id="ducf",
    length="2",
    minGap="0.5",
    maxSpeed="13",
    accel="3",
    decel="3",
    emergencyDecel="3",
    sigma="0",
    speedFactor="1",  # SUMO's default draws a per-vehicle speed factor; DUCF has none
)
DEPART_SPEED = "10"


# --- demand ----------------------------------------------------------------------------------------
def poisson_departures(
    density: float, duration_s: float, rng: np.random.Generator, headway_floor: float = HEADWAY_FLOOR
) -> np.ndarray:
    """Arrival times in [0, duration_s) with inter-arrival max(Exp(λ), floor), λ = density/3600 /s.

    Same process as DUCF's world, so at 2100 veh/h the effective rate is
    3600 / (1 + e^{-λ}/λ) ≈ 1840 veh/h per lane.
    """
    if density <= 0 or duration_s <= 0:
        return np.empty(0)
    mean_gap = 3600.0 / density
    # draw enough gaps in one go; top up in the rare case they do not reach duration_s
    n = int(duration_s / max(mean_gap, headway_floor) * 1.5) + 16
    times = np.cumsum(np.maximum(rng.exponential(mean_gap, n), headway_floor))
    while times[-1] < duration_s:
        more = np.cumsum(np.maximum(rng.exponential(mean_gap, n), headway_floor)) + times[-1]
        times = np.concatenate([times, more])
    return times[times < duration_s]


def approach_rng(seed: int, junction: int, approach: int) -> np.random.Generator:
    """One independent, reproducible stream per (seed, junction, approach)."""
    return np.random.default_rng([seed, junction, approach])


# --- network files ---------------------------------------------------------------------------------
def build_network(workdir: Path, n_junctions: int = 1) -> Path:
    """The benchmark's network (vehicle_interactor.sumo_network builds it); returns the .net.xml path."""
    spec = NetworkSpec(approach_length=APPROACH_LENGTH, exit_length=EXIT_LENGTH, lane_offset=LANE_OFFSET,
                       junction_type=JUNCTION_TYPE, n_junctions=n_junctions)
    return _build_network(workdir, spec)


def build_routes(workdir: Path, density: float, duration_s: float, seed: int, n_junctions: int = 1) -> tuple[Path, int]:
    """Write the explicit, time-sorted departures; returns the .rou.xml path and how many there are."""
    departures: list[tuple[float, int, str]] = []  # (time, junction, approach name)
    for j in range(n_junctions):
        for k, a in enumerate(APPROACHES):
            for t in poisson_departures(density, duration_s, approach_rng(seed, j, k)):
                departures.append((float(t), j, a.name))
    departures.sort()
    vtype = " ".join(f'{k}="{v}"' for k, v in VTYPE.items())
    lines = ["<routes>", f"  <vType {vtype}/>"]
    for j in range(n_junctions):
        for a in APPROACHES:
            lines.append(f'  <route id="r{j}_{a.name}" edges="j{j}_{a.name}_app j{j}_{a.exit_name}_exit"/>')
    for i, (t, j, name) in enumerate(departures):
        lines.append(
            f'  <vehicle id="v{i}" type="ducf" route="r{j}_{name}" depart="{t:.2f}" '
            f'departLane="0" departPos="base" departSpeed="{DEPART_SPEED}"/>'
        )
    lines.append("</routes>")
    routes = workdir / "ducf.rou.xml"
    routes.write_text("\n".join(lines) + "\n")
    return routes, len(departures)


# --- running ---------------------------------------------------------------------------------------
def _load_backend():
    """libsumo (in-process, no socket) if it loads; traci over a socket otherwise."""
    try:
        import libsumo

        return libsumo, "libsumo"
    except ImportError:
        import traci

        return traci, "traci"


def _sumo_args(net: Path, routes: Path, seed: int) -> list[str]:
    return [
        "-n", str(net),
        "-r", str(routes),
        "--step-length", str(DT),
        "--seed", str(seed),
        "--no-step-log", "true",
        "--no-warnings", "true",
        "--duration-log.disable", "true",
        "--time-to-teleport", "-1",  # nothing jams at an unregulated junction; never remove vehicles
        "--xml-validation", "never",
    ]  # fmt: skip


def _sumo_binary() -> str:
    try:
        return sumo_tool("sumo")
    except RuntimeError:
        return "sumo"


def _step_loop(sim, steps: int) -> tuple[int, float]:
    """The timed part: step, count vehicles in the network. Returns (vehicle_steps, wall seconds)."""
    step, count = sim.simulationStep, sim.vehicle.getIDCount
    vehicle_steps = 0
    t0 = time.perf_counter()
    for _ in range(steps):
        step()
        vehicle_steps += count()
    return vehicle_steps, time.perf_counter() - t0


def run_sumo(density: float, duration_s: float, seed: int, n_junctions: int = 1) -> dict:
    """Build the scenario in a temp dir, run it for ``duration_s`` simulated seconds, time the loop.

    Returns ``vehicle_steps`` (sum over steps of vehicles in the network), ``wall_s`` (loop only),
    ``steps``, plus diagnostics: ``backend``, ``demand`` (scheduled departures), ``inserted``,
    ``mean_vehicles`` (vehicles in the network per step, averaged).
    """
    sim, backend = _load_backend()
    steps = int(round(duration_s / DT))
    with tempfile.TemporaryDirectory(prefix="ducf_sumo_") as tmp:
        workdir = Path(tmp)
        net = build_network(workdir, n_junctions)
        routes, demand = build_routes(workdir, density, duration_s, seed, n_junctions)
        args = _sumo_args(net, routes, seed)
        if backend == "libsumo":
            sim.start(["sumo", *args])
        else:
            sim.start([_sumo_binary(), *args])
        try:
            vehicle_steps, wall = _step_loop(sim, steps)
            inserted = int(float(sim.simulation.getParameter("", "stats.vehicles.inserted")))
        finally:
            sim.close()
    return {
        "vehicle_steps": vehicle_steps,
        "wall_s": wall,
        "steps": steps,
        "backend": backend,
        "demand": demand,
        "inserted": inserted,
        "mean_vehicles": vehicle_steps / steps if steps else 0.0,
    }


if __name__ == "__main__":
    import argparse
    import json

    p = argparse.ArgumentParser(description="Run DUCF's scenario in SUMO once and print the counts.")
    p.add_argument("--density", type=float, default=2100.0, help="veh/hour per approach")
    p.add_argument("--duration", type=float, default=60.0, help="simulated seconds")
    p.add_argument("--seed", type=int, default=1)
    p.add_argument("--junctions", type=int, default=1)
    ns = p.parse_args()
    out = run_sumo(ns.density, ns.duration, ns.seed, ns.junctions)
    out["vehicle_steps_per_s"] = out["vehicle_steps"] / out["wall_s"] if out["wall_s"] else float("nan")
    print(json.dumps(out, indent=2))
