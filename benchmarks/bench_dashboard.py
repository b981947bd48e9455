"""What watching costs: rounds per minute of a `ducf up` with and without the live dashboard attached.

    python benchmarks/bench_dashboard.py [--repeats 3] [--rounds 20] [--intersections A=300,B=900,C=1500,D=2100]
                                         [--json docs/measurements/dashboard.json] [--quick]

Each repeat runs one `ducf up` (deploy.launcher.run_up: embedded router, aggregator, a trainer and a vehicle
interactor per intersection, no final evaluation) without the dashboard and one with it (``dashboard_port``:
`ducf dashboard` on the run's router, counting experience too, as `ducf up --dashboard` does) and a page
attached (a websocket client in this process that reads every push, so the vehicles publish their
snapshots and the dashboard builds and sends its state as it would for a browser). The order alternates
between repeats so that a machine getting busier does not favour one side.

A run's rate is measured between global models, not over its wall time (which is mostly the tiers'
start-up): rounds per minute = 60 × (n − 1) / (arrival of the last global model − arrival of the first),
the arrivals seen by the launcher's traffic watcher, leaving out the first ``SKIP`` models (their rounds
overlap the start-up of the tiers and of the dashboard). Printed: each run's rate, and per side the mean
with a 95 % confidence interval (Student's t over the repeats), the difference of the means, and each
repeat's on/off ratio (its two runs ran back to back) with their median; and, independent of how busy the
machine is, the CPU seconds of the dashboard process against those of every tier (``CpuMeter``). ``--summarize FILE`` prints the
summary again from a ``--json`` file.
``--quick`` (two intersections, three rounds, one repeat) is a smoke run that
tests/integration/test_benchmarks_quick.py runs, not a measurement.
"""

from __future__ import annotations

import argparse
import asyncio
import json
import math
import os
import shutil
import statistics
import tempfile
import threading
import time
from pathlib import Path

from _common import machine, print_table  # puts the repository on sys.path

from common import keys
from common.runtime import setup_logging
from common.zenoh_session import free_tcp_port
from deploy.launcher import run_up
from deploy.watcher import TrafficWatcher

FAST = ["federation.local_steps=60", "federation.round_deadline_s=60", "learning.steps_per_sim_second=10", "learning.publish_every=20",
        "learning.discard_factor=0.2"]
T95 = {1: 12.706, 2: 4.303, 3: 3.182, 4: 2.776, 5: 2.571, 6: 2.447, 7: 2.365, 8: 2.306, 9: 2.262, 10: 2.228}  # t(0.975, df)


class TimedWatcher(TrafficWatcher):
    """The launcher's watcher, also noting when each global model arrived (monotonic seconds)."""

    def __post_init__(self) -> None:
        super().__post_init__()
        self.model_times: list[float] = []

    def __call__(self, sample, router=None) -> None:
        if str(sample.key_expr) == keys.cloud_model():
            self.model_times.append(time.monotonic())
        super().__call__(sample, router)


class Page(threading.Thread):
    """A page attached to the dashboard: a websocket client that reads every push until stopped."""

    def __init__(self, port: int) -> None:
        super().__init__(daemon=True)
        self.port, self.pushes, self.snapshots, self.bytes = port, 0, 0, 0
        self.stopped = threading.Event()

    def run(self) -> None:
        import websockets

        async def follow() -> None:
            while not self.stopped.is_set():
                try:
                    async with websockets.connect(f"ws://127.0.0.1:{self.port}/ws", max_size=1 << 24) as ws:
                        while not self.stopped.is_set():
                            try:
                                text = await asyncio.wait_for(ws.recv(), 0.5)
                            except asyncio.TimeoutError:
                                continue
                            state = json.loads(text)
                            self.pushes, self.bytes, self.snapshots = self.pushes + 1, self.bytes + len(text), state["snapshots"]
                except (OSError, websockets.ConnectionClosed):
                    await asyncio.sleep(0.3)  # the dashboard is still starting, or stopping at the run's end

        asyncio.run(follow())


SKIP = 3  # global models left out at the start: the first rounds overlap the tiers' (and the dashboard's) start-up


class CpuMeter(threading.Thread):
    """CPU seconds (user + system, /proc/<pid>/stat) of every tier and of the dashboard process, read a few
    times a second; a process's last reading before it exits counts. Independent of how busy the machine is:
    the dashboard's share of the run's CPU is what watching costs, whatever the rate noise."""

    TICK = os.sysconf("SC_CLK_TCK")

    def __init__(self, dashboard_port: int | None) -> None:
        super().__init__(daemon=True)
        self.pids: dict[int, str] = {}
        self.cpu: dict[int, float] = {}
        self.marker = None if dashboard_port is None else f"--port\0{dashboard_port}"
        self.stopped = threading.Event()

    def tier_started(self, name: str, pid: int) -> None:
        self.pids[pid] = name

    def _find_dashboard(self) -> None:
        for entry in os.listdir("/proc"):
            if entry.isdigit() and int(entry) not in self.pids:
                try:
                    cmdline = Path(f"/proc/{entry}/cmdline").read_bytes().decode(errors="replace")
                except OSError:
                    continue
                if "deploy.cli\0dashboard" in cmdline and self.marker in cmdline:
                    self.pids[int(entry)] = "dashboard"

    def run(self) -> None:
        while not self.stopped.wait(0.25):
            if self.marker is not None and "dashboard" not in self.pids.values():
                self._find_dashboard()
            for pid in list(self.pids):
                try:
                    fields = Path(f"/proc/{pid}/stat").read_text().rsplit(")", 1)[1].split()
                    self.cpu[pid] = (int(fields[11]) + int(fields[12])) / self.TICK
                except (OSError, IndexError, ValueError):
                    pass

    def seconds(self) -> tuple[float, float]:
        """(CPU seconds of the tiers, of the dashboard)."""
        dash = sum(c for pid, c in self.cpu.items() if self.pids[pid] == "dashboard")
        return sum(self.cpu.values()) - dash, dash


def rounds_per_minute(times: list[float]) -> float | None:
    times = times[SKIP:] if len(times) > SKIP + 2 else times
    return 60.0 * (len(times) - 1) / (times[-1] - times[0]) if len(times) >= 2 and times[-1] > times[0] else None


def one_run(intersections, rounds: int, dashboard: bool) -> dict:
    out = Path(tempfile.mkdtemp(prefix="bench-dashboard-"))
    watcher, page, port = TimedWatcher(), None, None
    if dashboard:
        port = free_tcp_port()
    meter = CpuMeter(port)
    meter.start()
    try:
        if dashboard:
            page = Page(port)
            page.start()
        summary = run_up(intersections, out, [*FAST, f"federation.rounds={rounds}"], evaluate_seconds=0, progress=False,
                         watcher=watcher, dashboard_port=port, on_tier_start=meter.tier_started)
    finally:
        meter.stopped.set()
        meter.join(5)
        if page is not None:
            page.stopped.set()
            page.join(5)
        shutil.rmtree(out, ignore_errors=True)
    tiers_cpu, dashboard_cpu = meter.seconds()
    return {"dashboard": dashboard, "rounds_completed": summary["rounds_completed"], "wall_s": summary["wall_s"],
            "rounds_per_minute": rounds_per_minute(watcher.model_times), "page_pushes": page.pushes if page else 0,
            "page_bytes": page.bytes if page else 0, "snapshots_decoded": page.snapshots if page else 0,
            "tiers_cpu_s": round(tiers_cpu, 2), "dashboard_cpu_s": round(dashboard_cpu, 2)}


def mean_ci(values: list[float]) -> tuple[float, float | None]:
    """Mean and the half-width of its 95 % confidence interval (None with one value)."""
    mean = statistics.fmean(values)
    if len(values) < 2:
        return mean, None
    return mean, T95.get(len(values) - 1, 1.96) * statistics.stdev(values) / math.sqrt(len(values))


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__.split("\n\n")[0])
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--rounds", type=int, default=20)
    parser.add_argument("--intersections", default="A=300,B=900,C=1500,D=2100")
    parser.add_argument("--json", type=Path, help="write every run and the summary here")
    parser.add_argument("--quick", action="store_true", help="a smoke run: 2 intersections, 3 rounds, 1 repeat")
    parser.add_argument("--summarize", type=Path, help="print (and rewrite) the summary of the runs in this JSON file; run nothing")
    args = parser.parse_args()
    if args.summarize:
        saved = json.loads(args.summarize.read_text())
        return report(saved["runs"], saved["intersections"], saved["rounds"], saved["repeats"], args.summarize, saved["machine"])
    if args.quick:
        args.repeats, args.rounds, args.intersections = 1, 3, "A=600,B=1800"
    setup_logging(False, "WARNING")
    intersections = [(x, float(d)) for x, d in (item.split("=") for item in args.intersections.split(","))]
    runs = []
    for r in range(args.repeats):
        for dashboard in ((False, True) if r % 2 == 0 else (True, False)):
            run = one_run(intersections, args.rounds, dashboard)
            runs.append({"repeat": r, **run})
            print(f"repeat {r} dashboard={'on ' if dashboard else 'off'}: {run['rounds_completed']} rounds, "
                  f"{run['rounds_per_minute'] or 0:.1f} rounds/min, wall {run['wall_s']} s, CPU: tiers {run['tiers_cpu_s']} s"
                  + (f", dashboard {run['dashboard_cpu_s']} s" if dashboard else "")
                  + (f", page pushes {run['page_pushes']} ({run['page_bytes'] / 1e6:.2f} MB), snapshots decoded {run['snapshots_decoded']}"
                     if dashboard else ""), flush=True)
    report(runs, args.intersections, args.rounds, args.repeats, args.json)


def report(runs: list[dict], intersections: str, rounds: int, repeats: int, path: Path | None, machine_line: str | None = None) -> None:
    """Print per side the mean rate with its 95 % CI, and per repeat the on/off ratio of the two runs made
    back to back (the machine's load drifts less within a pair than across the whole benchmark)."""
    print(machine_line or machine())
    print(f"{len(intersections.split(','))} intersections, {rounds} rounds a run, {repeats} repeats a side")
    summary = {}
    rows = []
    for side in ("off", "on"):
        rates = [r["rounds_per_minute"] for r in runs if r["dashboard"] == (side == "on") and r["rounds_per_minute"]]
        mean, half = mean_ci(rates)
        summary[side] = {"runs": len(rates), "mean_rounds_per_minute": mean, "ci95_half_width": half, "rates": rates}
        rows.append([f"dashboard {side}", len(rates), f"{mean:.1f}", "-" if half is None else f"± {half:.1f}"])
    print_table(["", "runs", "rounds/min (mean)", "95 % CI"], rows)
    change = summary["on"]["mean_rounds_per_minute"] / summary["off"]["mean_rounds_per_minute"] - 1
    summary["relative_change"] = change
    print(f"with the dashboard and a page attached: {change:+.1%} rounds per minute")
    ratios = []
    for r in sorted({run["repeat"] for run in runs}):
        pair = {run["dashboard"]: run["rounds_per_minute"] for run in runs if run["repeat"] == r}
        if pair.get(True) and pair.get(False):
            ratios.append(pair[True] / pair[False])
    if ratios:
        summary["paired_on_off_ratios"] = ratios
        summary["paired_median_ratio"] = statistics.median(ratios)
        print(f"paired (each repeat's on/off, run back to back): median {statistics.median(ratios):.3f}, "
              f"each {', '.join(f'{q:.3f}' for q in ratios)}")
    watched = [r for r in runs if r["dashboard"] and r.get("tiers_cpu_s")]
    if watched:
        shares = [r["dashboard_cpu_s"] / (r["tiers_cpu_s"] + r["dashboard_cpu_s"]) for r in watched]
        per_round = [r["dashboard_cpu_s"] / r["rounds_completed"] for r in watched if r["rounds_completed"]]
        summary["dashboard_cpu_share"], summary["dashboard_cpu_s_per_round"] = shares, per_round
        print(f"the dashboard process's share of the run's CPU (tiers + dashboard): median {statistics.median(shares):.1%} "
              f"(each {', '.join(f'{q:.1%}' for q in shares)}); {statistics.median(per_round) * 1000:.0f} ms of CPU a round")
    if path:
        path.parent.mkdir(parents=True, exist_ok=True)
        path.write_text(json.dumps({"machine": machine_line or machine(), "intersections": intersections, "rounds": rounds,
                                    "repeats": repeats, "settings": FAST, "runs": runs, "summary": summary}, indent=1))


if __name__ == "__main__":
    main()
