"""The local launcher behind `ducf up`: an embedded router, one aggregator, N × (trainer, vehicle).

Every tier is its own OS process (a fresh interpreter, so no session is ever forked). The launcher's
router session also watches all traffic (`ducf/**`) and counts messages and bytes per link, which is
how the communication figures of a run are measured on real messages. Queries (the start-up model and
round fetches) are answered point to point and are not seen by the watcher.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from dataclasses import dataclass, field
from pathlib import Path

import zenoh

from common import keys
from common.codec import RejectCounter
from common.messages import EdgeMetrics, GlobalModel, LocalUpdate, RoundStart
from common.runtime import event

log = logging.getLogger("ducf.up")
DEFAULT_INTERSECTIONS = (("A", 300.0), ("B", 900.0), ("C", 1500.0), ("D", 2100.0))


def link_of(key: str) -> str | None:
    """The tier-to-tier link a key expression travels on."""
    parts = key.split("/")
    if parts[:2] == ["ducf", "edge"] and len(parts) >= 4:
        leaf = parts[-1]
        if leaf in ("experience", "clock", "experience_batch"):
            return "VI->ET"
        if leaf in ("model", "threshold"):
            return "ET->VI"
        if leaf == "metrics":
            return "VI->monitor"
    if key.startswith("ducf/cloud/update/"):
        return "ET->CA"
    if key in (keys.CLOUD_ROUND, keys.cloud_model()):
        return "CA->ET"
    return None


@dataclass
class TrafficWatcher:
    """Counts every sample on `ducf/**` per link and per key kind; keeps metrics and model messages."""

    messages: dict = field(default_factory=lambda: defaultdict(int))
    bytes: dict = field(default_factory=lambda: defaultdict(int))
    by_kind: dict = field(default_factory=lambda: defaultdict(lambda: [0, 0]))
    episodes: list = field(default_factory=list)
    global_models: list = field(default_factory=list)
    updates: list = field(default_factory=list)
    round_starts: list = field(default_factory=list)
    keep_payloads: bool = False
    rejects: RejectCounter = field(default_factory=lambda: RejectCounter(log))
    lock: threading.Lock = field(default_factory=threading.Lock)

    def __call__(self, sample: zenoh.Sample) -> None:
        key, payload = str(sample.key_expr), sample.payload.to_bytes()
        link = link_of(key)
        if link is None:
            return
        kind = key.split("/")[-1] if key.startswith("ducf/edge/") else key.split("/")[2]
        with self.lock:
            self.messages[link] += 1
            self.bytes[link] += len(payload)
            self.by_kind[kind][0] += 1
            self.by_kind[kind][1] += len(payload)
        if kind == "metrics":
            msg = self.rejects.decode(payload, EdgeMetrics, "metrics")
            if msg is not None:
                self.episodes.append((self.current_round(), msg))
        elif key == keys.cloud_model():
            msg = self.rejects.decode(payload, GlobalModel, "global_model")
            if msg is not None:
                self.global_models.append(msg)
        elif link == "ET->CA" and self.keep_payloads:
            msg = self.rejects.decode(payload, LocalUpdate, "local_update")
            if msg is not None:
                self.updates.append(msg)
        elif key == keys.CLOUD_ROUND and self.keep_payloads:
            msg = self.rejects.decode(payload, RoundStart, "round_start")
            if msg is not None:
                self.round_starts.append(msg)

    def current_round(self) -> int:
        return self.global_models[-1].round + 1 if self.global_models else 0

    def links(self) -> dict:
        with self.lock:
            return {link: {"messages": self.messages[link], "bytes": self.bytes[link]} for link in sorted(self.messages)}


@dataclass
class Tier:
    name: str
    argv: list[str]
    stats: Path
    process: subprocess.Popen | None = None
    signalled: bool = False


class Processes:
    """The tier processes of one run, with their logs and stats files under `out/`."""

    def __init__(self, out: Path, endpoint: str, sets: list[str], config: Path | None):
        self.out, self.endpoint, self.sets, self.config = out, endpoint, sets, config
        (out / "logs").mkdir(parents=True, exist_ok=True)
        self.tiers: dict[str, Tier] = {}

    def argv(self, command: str, *args: str, stats: Path) -> list[str]:
        base = [sys.executable, "-m", "deploy.cli", command, *args, "--connect", self.endpoint, "--stats", str(stats)]
        if self.config is not None:
            base += ["--config", str(self.config)]
        for s in self.sets:
            base += ["--set", s]
        return base

    def start(self, name: str, command: str, *args: str, daemon: bool = True) -> Tier:
        """Start `ducf COMMAND ARGS`; a daemon also gets the run's endpoint, config and stats file."""
        stats = self.out / "stats" / f"{name}.json"
        argv = self.argv(command, *args, stats=stats) if daemon else [sys.executable, "-m", "deploy.cli", command, *args]
        tier = Tier(name, argv, stats)
        logfile = open(self.out / "logs" / f"{name}.log", "ab")
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        tier.process = subprocess.Popen(tier.argv, stdout=logfile, stderr=subprocess.STDOUT, env=env)
        logfile.close()
        self.tiers[name] = tier
        event(log, "tier_started", name=name, pid=tier.process.pid)
        return tier

    def signal(self, name: str) -> None:
        """SIGTERM once: a second one could land after the daemon's handler is gone, during its exit."""
        tier = self.tiers[name]
        if tier.process.poll() is None and not tier.signalled:
            tier.process.send_signal(signal.SIGTERM)
            tier.signalled = True

    def stop(self, name: str, timeout_s: float = 15.0) -> int | None:
        self.signal(name)
        p = self.tiers[name].process
        if p.poll() is None:
            try:
                p.wait(timeout_s)
            except subprocess.TimeoutExpired:
                event(log, "tier_killed", logging.WARNING, name=name)
                p.kill()
                p.wait()
        return p.returncode

    def stop_all(self) -> dict[str, int | None]:
        """Vehicles first, then trainers, then the aggregator, so every upload finds its trainer listening
        (the counters of both ends then agree); each group stops in parallel."""
        codes: dict[str, int | None] = {}
        for prefix in ("vehicle", "trainer", "aggregator", ""):  # "" = whatever is left (a router)
            group = [n for n in self.tiers if n.startswith(prefix) and n not in codes]
            for name in group:
                self.signal(name)
            codes.update({name: self.stop(name) for name in group})
        return codes

    def read_stats(self, name: str) -> dict:
        path = self.tiers[name].stats
        return json.loads(path.read_text()) if path.exists() else {}


def intersection_summary(x: str, density: float, vi: dict, et: dict, episodes: list) -> dict:
    """Per intersection: driving metrics per round, training loss per round, experience counters."""
    per_round: dict[int, list] = defaultdict(list)
    for r, m in episodes:
        if m.intersection == x:
            per_round[r].append(m)
    rounds = []
    for r in sorted(per_round):
        ms = per_round[r]
        n = sum(m.vehicles for m in ms)
        rounds.append({
            "round": r,
            "episodes": len(ms),
            "vehicles": n,
            "collided": sum(m.collided for m in ms),
            "mean_velocity": sum(m.mean_velocity for m in ms) / len(ms),
            "discomfort_per_step": sum(m.discomfort_per_step for m in ms) / len(ms),
            "discomfort_sum": sum(m.discomfort_sum for m in ms) / len(ms),
        })
    generated, uploaded = vi.get("generated", 0), vi.get("uploaded", 0)
    return {
        "density": density,
        "driving": rounds,
        "train_loss": [(u["round"], u["train_loss"]) for u in et.get("updates", [])],
        "generated": generated,
        "uploaded": uploaded,
        "discarded": vi.get("discarded", 0),
        "communication_saving": (generated - uploaded) / generated if generated else 0.0,
        "received_by_trainer": et.get("received", 0),
        "stored": et.get("stored", 0),
        "train_steps": et.get("train_steps", 0),
        "bytes_sent_by_vehicles": vi.get("bytes_sent", 0),
    }


def evaluate(cfg, weights, densities: list[float], seconds: float, seeds: int) -> list[dict]:
    """Drive the final global model in each mode at each density (seeds as one batch), beside the rule."""
    import numpy as np

    from common.policy import NumpyPolicy
    from vehicle_interactor.world import World

    policy = NumpyPolicy(weights, hidden=cfg.learning.hidden)
    rows = []
    for density in densities:
        for mode in ("rule", "model+rule", "model"):
            runs = World(cfg, [density] * seeds, seed=list(range(101, 101 + seeds))).run(seconds, mode=mode, model=policy)
            row = {"density": density, "mode": mode, "seeds": seeds, "seconds": seconds,
                   "vehicles": int(sum(r["vehicles"] for r in runs)), "collided": int(sum(r["collided"] for r in runs))}
            for key in ("collision_ratio", "mean_velocity", "discomfort_per_step", "discomfort_sum"):
                row[key] = float(np.mean([r[key] for r in runs]))
            rows.append(row)
            event(log, "evaluated", **row)
    return rows


def run_up(
    intersections: list[tuple[str, float]],
    out: Path,
    sets: list[str],
    config: Path | None = None,
    port: int | None = None,
    resume: bool = False,
    evaluate_seconds: float = 120.0,
    evaluate_seeds: int = 3,
    evaluate_densities: list[float] | None = None,
    progress: bool = True,
    keep_payloads: bool = False,
    watcher: TrafficWatcher | None = None,
) -> dict:
    """Run one federated training over real processes; returns (and writes) the summary."""
    import shutil

    from common.config import load_config
    from common.model_file import write_model_file
    from common.zenoh_session import embedded_router, free_tcp_port

    out = Path(out)
    if not resume:
        for sub in ("experience", "aggregator", "stats"):
            shutil.rmtree(out / sub, ignore_errors=True)
    sets = [f"store.path={out / 'experience'}", f"federation.checkpoint_dir={out / 'aggregator'}", *sets]
    cfg = load_config(config, sets)
    endpoint = f"tcp/127.0.0.1:{port or free_tcp_port()}"
    watcher = watcher or TrafficWatcher(keep_payloads=keep_payloads)
    started = time.monotonic()
    with embedded_router([endpoint]) as router:
        subscriber = router.declare_subscriber("ducf/**", watcher)
        procs = Processes(out, endpoint, sets, config)
        try:
            procs.start("aggregator", "aggregator", "--set", f"federation.expected_trainers={len(intersections)}")
            for x, density in intersections:
                procs.start(f"trainer-{x}", "trainer", "--intersection", x, "--density", f"{density:g}")
                procs.start(f"vehicle-{x}", "vehicle", "--intersection", x, "--density", f"{density:g}")
            ca_code = _follow(procs, watcher, cfg.federation.rounds, progress)
        finally:  # whatever happens here (Ctrl-C included), no tier outlives the launcher
            codes = procs.stop_all()
            subscriber.undeclare()
    codes["aggregator"] = ca_code
    wall = time.monotonic() - started
    stats = {name: procs.read_stats(name) for name in procs.tiers}
    summary = {
        "endpoint": endpoint,
        "wall_s": round(wall, 2),
        "exit_codes": codes,
        "rounds": stats["aggregator"].get("rounds", []),
        "strategy": cfg.federation.strategy,
        "discard_factor": cfg.learning.discard_factor,
        "links": watcher.links(),
        "by_kind": {k: {"messages": v[0], "bytes": v[1]} for k, v in sorted(watcher.by_kind.items())},
        "intersections": {
            x: intersection_summary(x, d, stats.get(f"vehicle-{x}", {}), stats.get(f"trainer-{x}", {}), watcher.episodes)
            for x, d in intersections
        },
    }
    if watcher.global_models:
        final = watcher.global_models[-1]
        summary["global_model"] = str(write_model_file(out / "global_model.ducf", final))
        if evaluate_seconds > 0:
            densities = evaluate_densities or [d for _, d in intersections]
            summary["evaluation"] = evaluate(cfg, final.weights, densities, evaluate_seconds, evaluate_seeds)
    (out / "summary.json").write_text(json.dumps(summary, indent=1))
    event(log, "up_done", wall_s=summary["wall_s"], rounds=len(summary["rounds"]), summary=str(out / "summary.json"))
    return summary


def _follow(procs: Processes, watcher: TrafficWatcher, rounds: int, progress: bool) -> int:
    """Wait for the aggregator to finish its rounds, with a progress bar; stop early if a tier dies."""
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    ca = procs.tiers["aggregator"].process
    with Progress(TextColumn("rounds"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), disable=not progress, transient=False) as bar:
        task = bar.add_task("rounds", total=rounds)
        while ca.poll() is None:
            bar.update(task, completed=len(watcher.global_models))
            dead = [n for n, t in procs.tiers.items() if n != "aggregator" and t.process.poll() is not None]
            if dead:
                event(log, "tier_died", logging.ERROR, names=dead)
                procs.stop("aggregator")
                break
            time.sleep(0.2)
        bar.update(task, completed=len(watcher.global_models))
    return ca.wait()
