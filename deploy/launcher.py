"""The local launcher behind `ducf up`: embedded routers, one aggregator, N × (trainer, vehicle).

Every tier is its own OS process (a fresh interpreter, so no session is ever forked). The routers are
sessions of the launcher's own process (`deploy.topology`: one router, or with ``--topology edge-cloud``
a router per intersection site meshed with a cloud router, each site↔cloud link through a byte-counting
relay). Each router session also watches the traffic it routes (`ducf/edge/**` and `ducf/cloud/**` on the single router; a
site's own keys on a site router, `ducf/cloud/**` on the cloud router) and counts messages and bytes per
link and per router, which is how the communication figures of a run are measured on real messages.
Queries (the start-up model and round fetches) are answered point to point and are not seen by the
watcher (they do cross the relays).

Tiers are supervised like docker compose's `restart: on-failure`: one that dies (a signal, a non-zero
exit) is started again with the same argv after an exponential backoff, up to `max_restarts` times;
one that exits 0 on its own is done. The run ends when the aggregator exits 0 (its last round is done)
or when a tier has used up its restarts (`tier_gave_up`).
"""

from __future__ import annotations

import json
import logging
import os
import signal
import subprocess
import sys
import time
from collections import Counter, defaultdict
from dataclasses import dataclass, field
from pathlib import Path
from typing import TypeVar

from common.messages import GlobalModel
from common.runtime import event
from common.signing import AGGREGATOR, PUBLIC_FILE, init_key_set, trainer_identity
from common.stats import (AggregatorStats, DaemonStats, DrivingRound, IntersectionSummary, RoundRecord, TierReport, TrainerStats,
                          UpSummary, VehicleStats, parse_stats)
from common.validation import Bounds
from deploy.topology import CLOUD, EDGE_CLOUD, SINGLE, edge_cloud_report, open_network, plan
from deploy.watcher import TrafficWatcher

log = logging.getLogger("ducf.up")
S = TypeVar("S", bound=DaemonStats)
DEFAULT_INTERSECTIONS = (("A", 300.0), ("B", 900.0), ("C", 1500.0), ("D", 2100.0))
DEFAULT_MAX_RESTARTS = 5  # per tier; 0: the first death stops the run
BACKOFF_BASE_S, BACKOFF_CAP_S = 0.5, 8.0  # restart delays 0.5, 1, 2, 4, 8, 8 … s


def backoff_s(restarts: int, base_s: float = BACKOFF_BASE_S, cap_s: float = BACKOFF_CAP_S) -> float:
    """Seconds to wait before restarting a tier that has already been restarted `restarts` times:
    base, 2·base, 4·base … capped (0.5, 1, 2, 4, 8, 8 … by default)."""
    return min(cap_s, base_s * 2 ** min(restarts, 32))


def describe_exit(code: int | None) -> str:
    """0, 1 … for exit codes, the signal's name for a negative one (Popen's convention), '-' for none."""
    if code is None:
        return "-"
    if code < 0:
        try:
            return signal.Signals(-code).name
        except ValueError:
            return f"signal {-code}"
    return str(code)


@dataclass
class Tier:
    name: str
    argv: list[str]
    stats: Path
    process: subprocess.Popen | None = None
    signalled: bool = False
    restarts: int = 0
    exits: list[int] = field(default_factory=list)  # exit codes of the incarnations before the current one
    earlier_stats: list[dict | None] = field(default_factory=list)  # what each of them wrote (None: nothing)
    restart_at: float | None = None  # monotonic time of a scheduled restart
    done: bool = False  # exited 0 on its own: not restarted


class Processes:
    """The tier processes of one run, with their logs and stats files under `out/`.

    `on_start(name, pid)`, when given, is called after every start and restart (tests use it to learn pids).
    """

    def __init__(self, out: Path, endpoint: str, sets: list[str], config: Path | None, on_start=None):
        self.out, self.endpoint, self.sets, self.config, self.on_start = out, endpoint, sets, config, on_start
        (out / "logs").mkdir(parents=True, exist_ok=True)
        self.tiers: dict[str, Tier] = {}

    def argv(self, command: str, *args: str, stats: Path, endpoint: str | None = None) -> list[str]:
        base = [sys.executable, "-m", "deploy.cli", command, *args, "--connect", endpoint or self.endpoint, "--stats", str(stats)]
        if self.config is not None:
            base += ["--config", str(self.config)]
        for s in self.sets:
            base += ["--set", s]
        return base

    def start(self, name: str, command: str, *args: str, daemon: bool = True, endpoint: str | None = None) -> Tier:
        """Start `ducf COMMAND ARGS`; a daemon also gets the run's config, its stats file and the run's
        endpoint (or `endpoint`: its own router's)."""
        stats = self.out / "stats" / f"{name}.json"
        argv = self.argv(command, *args, stats=stats, endpoint=endpoint) if daemon else [sys.executable, "-m", "deploy.cli", command, *args]
        stats.unlink(missing_ok=True)  # a file left from an earlier run would pass for this one's
        tier = Tier(name, argv, stats)
        self.tiers[name] = tier
        self._spawn(tier)
        return tier

    def restart(self, name: str) -> Tier:
        """Start `name` again with exactly the same argv (its store and checkpoints stay where they are);
        the stats file the ended process wrote, if any, is kept in memory and as `stats/NAME.K.json`."""
        tier = self.tiers[name]
        tier.exits.append(tier.process.returncode)
        earlier = self.read_stats(name) or None
        if tier.stats.exists():
            tier.stats.replace(tier.stats.with_suffix(f".{len(tier.earlier_stats)}.json"))
        tier.earlier_stats.append(earlier)
        tier.restarts += 1
        tier.restart_at, tier.signalled = None, False
        self._spawn(tier)
        return tier

    def _spawn(self, tier: Tier) -> None:
        logfile = open(self.out / "logs" / f"{tier.name}.log", "ab")  # appended across restarts
        env = dict(os.environ, PYTHONUNBUFFERED="1")
        tier.process = subprocess.Popen(tier.argv, stdout=logfile, stderr=subprocess.STDOUT, env=env)
        logfile.close()
        event(log, "tier_started", name=tier.name, pid=tier.process.pid)
        if self.on_start is not None:
            self.on_start(tier.name, tier.process.pid)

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
        """The stats file of `name`'s current (or last) process; {} when it wrote none (killed) or a bad one."""
        try:
            return json.loads(self.tiers[name].stats.read_text())
        except (OSError, ValueError):
            return {}

    def incarnations(self, name: str) -> list[dict | None]:
        """What each process of `name` wrote, oldest first; None for one that wrote nothing (killed)."""
        return [*self.tiers[name].earlier_stats, self.read_stats(name) or None]

    def tier_report(self, name: str, final: int | None, peak_rss_mb: float | None = None) -> TierReport:
        """Restarts and exit codes of one tier (negative: killed by that signal), for the summary."""
        tier = self.tiers[name]
        stats = self.incarnations(name)
        return TierReport(restarts=tier.restarts, exits=list(tier.exits), final=final, stats_missing=sum(s is None for s in stats),
                          peak_rss_mb=peak_rss_mb)


def sum_counts(dicts) -> dict[str, int]:
    """label → count, summed over several such dicts."""
    total: Counter[str] = Counter()
    for d in dicts:
        total.update(d or {})
    return dict(sorted(total.items()))


def parsed_stats(stats: dict | None) -> DaemonStats | None:
    """A stats file's content as its role's model; None for none, or for one that fits no model (logged)."""
    if not stats:
        return None
    try:
        return parse_stats(stats)
    except ValueError as exc:
        event(log, "stats_unreadable", logging.WARNING, role=stats.get("role"), error=str(exc)[:300])
        return None


def merge_incarnations(stats: list[dict | None]) -> DaemonStats | None:
    """One tier's stats over its processes: its role's per-process counters summed, its record lists joined,
    refusals summed, everything else from the last process that wrote stats (a killed one writes none: its
    counters are lost); None when none did."""
    written = [s for s in map(parsed_stats, stats) if s is not None]
    if not written:
        return None
    last = written[-1]
    merged = {key: sum(getattr(s, key, 0) for s in written) for key in last.per_process_counters}
    merged |= {key: [item for s in written for item in getattr(s, key, [])] for key in last.record_lists}
    merged["rejected"] = sum_counts(s.rejected for s in written)
    peaks = [s.peak_rss_mb for s in written if s.peak_rss_mb is not None]
    merged["peak_rss_mb"] = max(peaks) if peaks else None  # of any one process
    return last.model_copy(update=merged)


def of_role(stats: DaemonStats | None, model: type[S]) -> S:
    """`stats` when they are `model`'s (the role the tier was started as), else that role's empty stats."""
    return stats if isinstance(stats, model) else model()


def by_round(records: list[RoundRecord]) -> list[RoundRecord]:
    """One record per distinct round (the last one given wins), by round."""
    return [r for _, r in sorted({r.round: r for r in records}.items())]


def completed_rounds(records: list[RoundRecord], last_checkpointed: int | None) -> list[RoundRecord]:
    """The aggregator's round records, one per distinct round, with a stub {round, seen_by: "checkpoint"} for
    each round up to its newest checkpoint whose record was lost with a killed aggregator. Rounds complete
    in order, so a checkpoint of round r says every round up to r was aggregated. Nothing here comes from
    the wire: any client can publish a GlobalModel, only the aggregator writes its checkpoints."""
    known = {r.round for r in records}
    last = -1 if last_checkpointed is None else last_checkpointed
    stubs = [RoundRecord(round=r, seen_by="checkpoint") for r in range(last + 1) if r not in known]
    return by_round([*stubs, *records])


def final_global_model(checkpoint_dir: Path, cfg) -> GlobalModel | None:
    """The run's result: the aggregator's newest usable checkpoint as a GlobalModel message (None: no round
    was aggregated). What the watcher saw on the wire is traffic accounting only."""
    from cloud_aggregator import load_latest_checkpoint
    from common.codec import weights_to_wire
    from common.policy import expected_shapes

    ckpt = load_latest_checkpoint(checkpoint_dir, expected_shapes(cfg.learning.hidden), cfg.limits.max_weight_abs)
    if ckpt is None:
        return None
    return GlobalModel(run_id=ckpt.extra["run_id"], round=ckpt.round, version=ckpt.version, weights=weights_to_wire(ckpt.arrays),
                       strategy=ckpt.strategy, state_features=cfg.state.features)


def intersection_summary(x: str, density: float, vi: VehicleStats, et: TrainerStats, episodes: list,
                         ca_rounds: list[RoundRecord] = ()) -> IntersectionSummary:
    """Per intersection: driving metrics per round, training loss per round, experience counters.

    The loss of a round is the trainer's last update for it, else the one the aggregator recorded
    (`ca_rounds`; a killed trainer's own records are lost with it)."""
    per_round: dict[int, list] = defaultdict(list)
    for r, m in episodes:
        if m.intersection == x:
            per_round[r].append(m)
    rounds = []
    for r in sorted(per_round):
        ms = per_round[r]
        n = sum(m.vehicles for m in ms)
        rounds.append(DrivingRound(
            round=r,
            episodes=len(ms),
            vehicles=n,
            collided=sum(m.collided for m in ms),
            mean_velocity=sum(m.mean_velocity for m in ms) / len(ms),
            discomfort_per_step=sum(m.discomfort_per_step for m in ms) / len(ms),
            discomfort_sum=sum(m.discomfort_sum for m in ms) / len(ms),
        ))
    losses = {r.round: r.train_loss[x] for r in ca_rounds if x in r.train_loss}
    losses.update({u.round: u.train_loss for u in et.updates})
    return IntersectionSummary(
        density=density,
        driving=rounds,
        train_loss=sorted(losses.items()),
        generated=vi.generated,
        uploaded=vi.uploaded,
        discarded=vi.discarded,
        communication_saving=(vi.generated - vi.uploaded) / vi.generated if vi.generated else 0.0,
        received_by_trainer=et.received,
        stored=et.stored,
        train_steps=et.train_steps,
        bytes_sent_by_vehicles=vi.bytes_sent,
        global_version=vi.global_version,
        shield=vi.shield,
    )


def run_key_set(directory: Path, intersections: list[str]) -> tuple[dict[str, Path], Path]:
    """The run's key set (one per run: `ducf up` clears it unless --resume): identity → key file, and public.json."""
    return init_key_set(directory, intersections), directory / PUBLIC_FILE


def signing_sets(keyed: tuple[dict[str, Path], Path] | None, identity: str | None) -> list[str]:
    """The --set options that make a tier sign as ``identity`` (None: verify only) and trust the run's keys."""
    if keyed is None:
        return []
    files, public = keyed
    out = ["--set", f"security.trusted_keys={json.dumps(str(public))}"]
    if identity is not None:
        out += ["--set", f"security.signing_key={json.dumps(str(files[identity]))}"]
    return out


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
    max_restarts: int = DEFAULT_MAX_RESTARTS,
    on_tier_start=None,
    topology: str = SINGLE,
    signing: bool = True,
    dashboard_port: int | None = None,
) -> dict:
    """Run one federated training over real processes; returns (and writes) the summary.

    A tier that dies is restarted up to `max_restarts` times (see `supervise`); `on_tier_start(name, pid)`
    is called after every start and restart of a tier. `topology` is ``single`` (one router, on `port`)
    or ``edge-cloud`` (a router per intersection and a cloud router on `port`; see `deploy.topology`).
    With `signing` (the default) the run gets its own key set in ``out/keys``: the aggregator and the
    trainers sign what steers the federation, and every tier verifies it (common/signing.py).
    With `dashboard_port`, `ducf dashboard` serves the run's live page on 127.0.0.1 at that port (its log is
    ``out/logs/dashboard.log``).
    """
    import shutil

    from common.config import load_config
    from common.model_file import write_model_file
    from common.policy import expected_shapes

    out = Path(out)
    network = plan(topology, [x for x, _ in intersections], port)  # a bad topology fails before anything is removed
    if not resume:
        for sub in ("experience", "aggregator", "stats", "keys"):
            shutil.rmtree(out / sub, ignore_errors=True)
    sets = [f"store.path={out / 'experience'}", f"federation.checkpoint_dir={out / 'aggregator'}", *sets]
    cfg = load_config(config, sets)
    endpoint = network.cloud.endpoint
    watcher = (watcher or TrafficWatcher(keep_payloads=keep_payloads)).limit(
        cfg.federation.rounds, [x for x, _ in intersections], expected_shapes(cfg.learning.hidden),
        Bounds.from_config(cfg), out / "aggregator")
    started = time.monotonic()
    with open_network(network, watcher) as net:
        procs = Processes(out, endpoint, sets, config, on_start=on_tier_start)
        keyed = run_key_set(out / "keys", [x for x, _ in intersections]) if signing else None
        viewer = None
        try:
            if dashboard_port is not None:
                viewer = start_dashboard(out, endpoint, dashboard_port, sets, config)
            procs.start("aggregator", "aggregator", "--set", f"federation.expected_trainers={len(intersections)}",
                        *signing_sets(keyed, AGGREGATOR))
            for x, density in intersections:
                site = network.endpoint_of(x)
                procs.start(f"trainer-{x}", "trainer", "--intersection", x, "--density", f"{density:g}",
                            *signing_sets(keyed, trainer_identity(x)), endpoint=site)
                procs.start(f"vehicle-{x}", "vehicle", "--intersection", x, "--density", f"{density:g}",
                            *signing_sets(keyed, None), endpoint=site)
            ca_code, gave_up = supervise(procs, watcher, cfg.federation.rounds, progress, max_restarts)
        finally:  # whatever happens here (Ctrl-C included), no tier outlives the launcher
            codes = procs.stop_all()
            if viewer is not None:
                stop_dashboard(viewer)
    codes["aggregator"] = ca_code
    wall = time.monotonic() - started
    stats = {name: merge_incarnations(procs.incarnations(name)) for name in procs.tiers}
    final = final_global_model(out / "aggregator", cfg)
    aggregator = of_role(stats["aggregator"], AggregatorStats)
    rounds = completed_rounds(by_round(aggregator.rounds), None if final is None else final.round)
    refusals = {name: s.rejected if s is not None else {} for name, s in stats.items()}
    refusals["watcher"] = watcher.refusals()
    router_links = watcher.router_links()
    summary = UpSummary(
        endpoint=endpoint,
        wall_s=round(wall, 2),
        exit_codes=codes,
        rounds_completed=len(rounds),
        rounds=rounds,
        tiers={name: procs.tier_report(name, codes.get(name), s.peak_rss_mb if s is not None else None) for name, s in stats.items()},
        gave_up=gave_up,
        refusals=refusals,
        strategy=cfg.federation.strategy,
        discard_factor=cfg.learning.discard_factor,
        topology=network.topology,
        links=watcher.links(),
        routers={r.name: {"endpoint": r.endpoint, "watch": r.watch, "links": router_links.get(r.name, {})} for r in network.routers},
        by_kind={k: {"messages": v[0], "bytes": v[1]} for k, v in sorted(watcher.by_kind.items())},
        global_model_messages=watcher.global_model_messages,
        intersections={
            x: intersection_summary(x, d, of_role(stats.get(f"vehicle-{x}"), VehicleStats), of_role(stats.get(f"trainer-{x}"), TrainerStats),
                                    watcher.episodes, rounds)
            for x, d in intersections
        },
    )
    if network.topology == EDGE_CLOUD:
        summary.edge_cloud = edge_cloud_report(network, net, router_links, watcher.bytes_by_intersection(CLOUD, "ET->CA"))
    if final is not None:
        summary.global_model = str(write_model_file(out / "global_model.ducf", final))
        if evaluate_seconds > 0:
            from vehicle_interactor import evaluate

            densities = evaluate_densities or [d for _, d in intersections]
            summary.evaluation = evaluate(cfg, final.weights, densities, evaluate_seconds, evaluate_seeds)
    written = summary.to_json()
    (out / "summary.json").write_text(json.dumps(written, indent=1))
    event(log, "up_done", wall_s=summary.wall_s, rounds=len(rounds), restarts=sum(t.restarts for t in summary.tiers.values()),
          gave_up=gave_up, summary=str(out / "summary.json"))
    return written


def start_dashboard(out: Path, endpoint: str, port: int, sets: list[str], config: Path | None,
                    watch_experience: bool = False) -> subprocess.Popen:
    """`ducf dashboard` on the run's router, as a process of its own: it is a client like any other, and its
    work (decoding snapshots, serving the page) does not run in the launcher that counts the traffic. It does
    not subscribe to experience (`watch_experience`): one more subscriber of every vehicle's every step
    would take CPU from the tiers, and the interactors' clocks already carry their counts."""
    argv = [sys.executable, "-m", "deploy.cli", "dashboard", "--connect", endpoint, "--port", str(port)]
    argv += ["--watch-experience"] if watch_experience else []
    argv += ["--config", str(config)] if config is not None else []
    for item in sets:
        argv += ["--set", item]
    with open(out / "logs" / "dashboard.log", "ab") as logfile:
        process = subprocess.Popen(argv, stdout=logfile, stderr=subprocess.STDOUT, env=dict(os.environ, PYTHONUNBUFFERED="1"))
    event(log, "dashboard_started", url=f"http://127.0.0.1:{port}/", pid=process.pid)
    return process


def stop_dashboard(process: subprocess.Popen, timeout_s: float = 10.0) -> None:
    """SIGTERM (uvicorn stops on it), then SIGKILL if it has not exited in `timeout_s`."""
    if process.poll() is None:
        process.terminate()
        try:
            process.wait(timeout_s)
        except subprocess.TimeoutExpired:
            process.kill()
            process.wait()


def supervise(procs: Processes, watcher: TrafficWatcher, rounds: int, progress: bool,
              max_restarts: int = DEFAULT_MAX_RESTARTS, poll_s: float = 0.2) -> tuple[int | None, str | None]:
    """Follow the tiers until the aggregator exits 0 (its rounds are done), with a progress bar.

    A tier that dies (a signal or a non-zero exit) is restarted with the same argv after `backoff_s`
    (without blocking the others), at most `max_restarts` times; one that exits 0 on its own is left
    alone (a vehicle with a finite number of episodes). Returns the aggregator's exit code and the name
    of the tier that used up its restarts (None when none did); in that case the aggregator is stopped.
    """
    from rich.progress import BarColumn, Progress, TextColumn, TimeElapsedColumn

    with Progress(TextColumn("rounds"), BarColumn(), TextColumn("{task.completed}/{task.total}"),
                  TimeElapsedColumn(), disable=not progress, transient=False) as bar:
        task = bar.add_task("rounds", total=rounds)
        try:
            while True:
                bar.update(task, completed=len(watcher.rounds_seen()))
                now = time.monotonic()
                for name, tier in procs.tiers.items():
                    if tier.restart_at is not None:
                        if now >= tier.restart_at:
                            procs.restart(name)
                        continue
                    code = None if tier.done else tier.process.poll()
                    if code is None:
                        continue
                    if code == 0:
                        if name == "aggregator":
                            return 0, None
                        tier.done = True
                        event(log, "tier_exited", name=name, exit=0)
                    elif tier.restarts >= max_restarts:
                        event(log, "tier_gave_up", logging.ERROR, name=name, exit=code, signal=describe_exit(code),
                              restarts=tier.restarts, max_restarts=max_restarts)
                        return procs.stop("aggregator"), name
                    else:
                        delay = backoff_s(tier.restarts)
                        tier.restart_at = now + delay
                        event(log, "tier_restarted", logging.WARNING, name=name, exit=code, restarts=tier.restarts + 1,
                              backoff_s=delay)
                time.sleep(poll_s)
        finally:
            bar.update(task, completed=len(watcher.rounds_seen()))
