"""The largest fleet one vehicle interactor and one edge trainer sustain in real time, nothing lost.

    python benchmarks/bench_fleet.py [--fleets 250,500,1000,2000,4000] [--seconds 10] [--quick]

For each fleet size N: this process runs the vehicle interactor's own upload path
(``VehicleInteractor.upload``: records, per-vehicle keys, counters) for N vehicles every 0.1 s of wall
clock (10 Hz, real time), each vehicle on its own key, through an embedded router on 127.0.0.1 to a
real ``ducf trainer`` process (its stats file says what it received and stored). States are real ones
from the world at 2100 veh/lane/h, so the trainer's validation passes them. A fleet is *sustained*
when the publisher never fell a whole tick (0.1 s) behind its 10 Hz schedule and the trainer stored
every uploaded experience. ``--quick`` (one fleet of 250 for 2 s) is a smoke run that
tests/integration/test_benchmarks_quick.py runs, not a measurement.
"""

from __future__ import annotations

import argparse
import json
import signal
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import keys  # noqa: E402
from common.config import load_config  # noqa: E402
from common.runtime import StopFlag  # noqa: E402
from common.zenoh_session import embedded_router, free_tcp_port, open_session  # noqa: E402
from vehicle_interactor.daemon import VehicleInteractor  # noqa: E402
from vehicle_interactor import StepExperience, World  # noqa: E402

TICK_S = 0.1


def real_states(cfg, n: int) -> tuple[np.ndarray, np.ndarray]:
    """n states and rule actions the world produced (tiled from a 2100 veh/lane/h run)."""
    world = World(cfg, [2100.0], seed=[3])
    states, actions = [], []
    for _ in range(600):
        exp = world.step("rule", want_experience=True)
        if exp is not None and exp.state.shape[0]:
            states.append(exp.state)
            actions.append(exp.rule_action)
    s, a = np.concatenate(states), np.concatenate(actions)
    idx = np.arange(n) % len(a)
    return s[idx], a[idx]


def wait_alive(session, key: str, timeout_s: float) -> None:
    deadline = time.monotonic() + timeout_s
    while not any(r.ok is not None for r in session.liveliness().get(key, timeout=1.0)):
        if time.monotonic() > deadline:
            raise RuntimeError(f"{key} did not come up in {timeout_s} s")
        time.sleep(0.2)


def run_fleet(n: int, seconds: float) -> dict:
    tmp = Path(tempfile.mkdtemp())
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    sets = [f"store.path={tmp / 'store'}", "store.max_records=10000000", "limits.max_inbox=10000000"]
    cfg = load_config(None, [*sets, f"zenoh.connect=['{endpoint}']"])
    states, actions = real_states(cfg, n)
    with embedded_router([endpoint]):
        argv = [sys.executable, "-m", "deploy.cli", "trainer", "--intersection", "A", "--density", "2100",
                "--connect", endpoint, "--stats", str(tmp / "trainer.json"), *[a for s in sets for a in ("--set", s)]]
        trainer = subprocess.Popen(argv, stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL, cwd=ROOT)
        with open_session(cfg.zenoh) as session:
            vi = VehicleInteractor(cfg, session, "A", 2100.0, StopFlag(install=False))
            wait_alive(session, keys.alive(keys.ROLE_ET, "A"), 60)  # its subscriptions come before its token
            time.sleep(0.5)
            ticks, behind, start = int(seconds / TICK_S), 0.0, time.perf_counter()
            for t in range(ticks):
                exp = StepExperience(intersection=np.zeros(n, dtype=int), vehicle_id=np.arange(n), state=states,
                                     rule_action=actions, model_action=None, time=t * TICK_S)
                vi.sim_clock = t * TICK_S
                vi.upload(exp, episode=t, policy=None, version=0, threshold=None)
                lag = start + (t + 1) * TICK_S - time.perf_counter()
                if lag > 0:
                    time.sleep(lag)
                behind = max(behind, -lag)  # how far the fleet fell behind its 10 Hz schedule
            elapsed = time.perf_counter() - start
            uploaded = vi.counters.totals()["uploaded"]
            time.sleep(2.0)  # let the trainer drain its inbox
        trainer.send_signal(signal.SIGTERM)
        trainer.wait(60)
    stats = json.loads((tmp / "trainer.json").read_text())
    return {"vehicles": n, "msgs_per_s_target": n / TICK_S, "uploaded": uploaded, "received": stats["received"],
            "stored": stats["stored"], "lost": uploaded - stats["stored"], "max_behind_s": round(behind, 3),
            "elapsed_s": round(elapsed, 2), "sustained": behind < TICK_S and uploaded == stats["stored"]}


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--fleets", default="250,500,1000,2000,4000")
    parser.add_argument("--seconds", type=float, default=10.0)
    parser.add_argument("--quick", action="store_true", help="one fleet of 250 for 2 s: a smoke run, not a measurement")
    args = parser.parse_args()
    if args.quick:
        args.fleets, args.seconds = "250", 2.0
    rows = [run_fleet(int(n), args.seconds) for n in args.fleets.split(",")]
    print(f"{'vehicles':>9} {'msg/s':>8} {'uploaded':>9} {'stored':>9} {'lost':>6} {'max behind (s)':>15} {'sustained':>10}")
    for r in rows:
        print(f"{r['vehicles']:>9} {r['msgs_per_s_target']:>8.0f} {r['uploaded']:>9} {r['stored']:>9} {r['lost']:>6} "
              f"{r['max_behind_s']:>15.3f} {str(r['sustained']):>10}")
    best = max((r["vehicles"] for r in rows if r["sustained"]), default=0)
    print(f"largest sustained fleet: {best} vehicles at 10 Hz (goal ≥ 1,000: {'met' if best >= 1000 else 'not met'})")
    print(json.dumps(rows))


if __name__ == "__main__":
    main()
