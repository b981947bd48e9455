"""How a whole federation's cost grows with the number of intersections: time, messages and memory.

    python benchmarks/bench_scale.py [--counts 1,2,4,8,16] [--rounds 3] [--out scale.json] [--quick]

For each count C, one ``ducf up`` (deploy.launcher.run_up: an embedded router, the aggregator, C edge
trainers and C vehicle interactors as separate processes) over intersections x0 … x{C-1} at densities
cycling 300/900/1500/2100 veh/lane/h, ``--rounds`` rounds, no final evaluation. Printed per C:

* whether every round completed, the run's wall time (tiers' start-up and shutdown included) and the median of the aggregator's
  ``rounds[].seconds`` (RoundStart published → GlobalModel published);
* messages per second: every message the launcher's router saw on the links VI→ET, ET→VI, ET→CA, CA→ET
  and VI→monitor (the summary's ``links``), over the run's wall time;
* resident memory: every tier process's VmRSS, read from /proc a few times a second from the moment
  ``run_up(on_tier_start=…)`` reports its pid (restarts included); the peak of each role's largest
  process, and the peak total over all tiers plus this process (which hosts the router and the traffic
  watcher). RSS counts the libraries processes share (torch, numpy) once per process, so the peak total
  of PSS (/proc/<pid>/smaps_rollup, shared pages split between their users) is printed beside it.

Then whether the issue's goals hold: C = 16 completes all rounds within 8 GB in total, and no vehicle
interactor and no aggregator passes 150 MB. ``--out FILE`` also writes every figure as JSON.
``--quick`` (one intersection, one short round: 60 local steps) is a smoke run that
tests/integration/test_benchmarks_quick.py runs, not a measurement.
"""

from __future__ import annotations

import argparse
import json
import os
import shutil
import statistics
import tempfile
import threading
from collections import defaultdict
from pathlib import Path

from _common import machine, print_table, proc_kb  # puts the repository on sys.path

from common.runtime import setup_logging
from deploy.launcher import run_up

DENSITIES = (300.0, 900.0, 1500.0, 2100.0)
ROLES = ("vehicle", "trainer", "aggregator")
TOTAL_GOAL_MB, TIER_GOAL_MB, GOAL_COUNT = 8 * 1024, 150, 16


class MemorySampler:
    """Samples the VmRSS (and PSS) of every tier process every ``interval_s`` in a thread; keeps the peak
    RSS per tier name and the peak totals, each total taken over one sampling instant."""

    def __init__(self, interval_s: float) -> None:
        self.interval_s = interval_s
        self.pids: dict[str, int] = {}  # tier name → its current process (a restart replaces it)
        self.peak_kb: dict[str, int] = defaultdict(int)
        self.peak_total_kb = self.peak_pss_kb = 0
        self.samples = 0
        self.lock, self.stopped = threading.Lock(), threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def on_tier_start(self, name: str, pid: int) -> None:
        with self.lock:
            self.pids[name] = pid

    def _run(self) -> None:
        while not self.stopped.wait(self.interval_s):
            with self.lock:
                tiers = list(self.pids.items())
            total = proc_kb(os.getpid()) or 0
            pss = proc_kb(os.getpid(), "Pss", "smaps_rollup") or 0
            for name, pid in tiers:
                rss = proc_kb(pid)
                if rss is not None:
                    self.peak_kb[name] = max(self.peak_kb[name], rss)
                    total += rss
                    pss += proc_kb(pid, "Pss", "smaps_rollup") or 0
            self.peak_total_kb, self.peak_pss_kb = max(self.peak_total_kb, total), max(self.peak_pss_kb, pss)
            self.samples += 1

    def __enter__(self) -> "MemorySampler":
        self.thread.start()
        return self

    def __exit__(self, *exc) -> None:
        self.stopped.set()
        self.thread.join()

    def peak_by_role_mb(self) -> dict[str, float]:
        """The peak RSS of each role's largest process (MB): the figure a per-tier goal is about."""
        return {role: max((kb for name, kb in self.peak_kb.items() if name.split("-")[0] == role), default=0) / 1024
                for role in ROLES}


def run_count(count: int, rounds: int, sets: list[str], workdir: Path, interval_s: float) -> dict:
    """One `ducf up` of `count` intersections; its timings, message rate and peak memory."""
    intersections = [(f"x{i}", DENSITIES[i % len(DENSITIES)]) for i in range(count)]
    with MemorySampler(interval_s) as memory:
        summary = run_up(intersections, workdir / f"c{count}", [f"federation.rounds={rounds}", *sets], evaluate_seconds=0,
                         progress=False, on_tier_start=memory.on_tier_start)
    messages = sum(link["messages"] for link in summary["links"].values())
    return {
        "intersections": count,
        "rounds": rounds,
        "rounds_completed": summary["rounds_completed"],
        "aggregator_exit": summary["exit_codes"].get("aggregator"),
        "restarts": sum(t["restarts"] for t in summary["tiers"].values()),
        "wall_s": summary["wall_s"],
        "round_s": statistics.median(r["seconds"] for r in summary["rounds"] if "seconds" in r),
        "messages": messages,
        "messages_per_s": messages / summary["wall_s"],
        "links": summary["links"],
        "peak_rss_mb": memory.peak_by_role_mb(),
        "peak_rss_mb_by_tier": {name: kb / 1024 for name, kb in sorted(memory.peak_kb.items())},
        "peak_total_rss_mb": memory.peak_total_kb / 1024,
        "peak_total_pss_mb": memory.peak_pss_kb / 1024,
        "memory_samples": memory.samples,
    }


def goals(results: list[dict]) -> list[tuple[str, bool]]:
    """The issue's goals, each with whether this run met it."""
    complete = [r for r in results if r["rounds_completed"] == r["rounds"] and r["aggregator_exit"] == 0]
    out = []
    big = [r for r in results if r["intersections"] == GOAL_COUNT]
    if big:
        r = big[0]
        out.append((f"{GOAL_COUNT} intersections complete all {r['rounds']} rounds", r in complete))
        out.append((f"{GOAL_COUNT} intersections: total resident memory {r['peak_total_rss_mb']:,.0f} MB "
                    f"≤ {TOTAL_GOAL_MB:,} MB", r["peak_total_rss_mb"] <= TOTAL_GOAL_MB))
    for role in ("vehicle", "aggregator"):
        worst = max(r["peak_rss_mb"][role] for r in results)
        out.append((f"every {role} process ≤ {TIER_GOAL_MB} MB (largest: {worst:.0f} MB)", worst <= TIER_GOAL_MB))
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--counts", default="1,2,4,8,16", help="numbers of intersections, comma-separated")
    parser.add_argument("--rounds", type=int, default=3, help="federated rounds per run (federation.rounds)")
    parser.add_argument("--set", dest="sets", action="append", default=[], help="a config override for every tier, e.g. "
                        "federation.local_steps=60")
    parser.add_argument("--interval", type=float, default=0.25, help="seconds between memory samples")
    parser.add_argument("--out", type=Path, help="also write the results here as JSON")
    parser.add_argument("--keep", type=Path, help="keep each run's directory (logs, stats, summary.json) under here")
    parser.add_argument("--quick", action="store_true", help="one intersection, one round of 60 local steps: a smoke run, "
                        "not a measurement")
    args = parser.parse_args()
    if args.quick:
        args.counts, args.rounds = "1", 1
        args.sets = ["federation.local_steps=60", "learning.steps_per_sim_second=10", *args.sets]
    counts = [int(c) for c in args.counts.split(",")]
    setup_logging(level="WARNING")  # the launcher's warnings (a tier restarted or killed) with their fields

    print(machine())
    workdir = args.keep or Path(tempfile.mkdtemp(prefix="bench_scale_"))
    try:
        results = [run_count(c, args.rounds, args.sets, workdir, args.interval) for c in counts]
    finally:
        if args.keep is None:
            shutil.rmtree(workdir, ignore_errors=True)

    print(f"\n`ducf up`, {args.rounds} rounds, no evaluation; peak RSS per role = its largest process; totals include "
          "this process (router + watcher)\n")
    print_table(["intersections", "rounds done", "wall (s)", "s/round (median)", "messages/s", "vehicle (MB)", "trainer (MB)",
                 "aggregator (MB)", "total RSS (MB)", "total PSS (MB)", "restarts"],
                [[r["intersections"], f"{r['rounds_completed']}/{r['rounds']}", f"{r['wall_s']:.1f}", f"{r['round_s']:.1f}",
                  f"{r['messages_per_s']:,.0f}", *(f"{r['peak_rss_mb'][role]:.0f}" for role in ROLES),
                  f"{r['peak_total_rss_mb']:,.0f}", f"{r['peak_total_pss_mb']:,.0f}", r["restarts"]] for r in results])
    print()
    met = goals(results)
    for text, ok in met:
        print(f"goal {'met' if ok else 'NOT met'}: {text}")
    if args.out:
        args.out.write_text(json.dumps({"machine": machine(), "results": results, "goals": dict(met)}, indent=1))


if __name__ == "__main__":
    main()
