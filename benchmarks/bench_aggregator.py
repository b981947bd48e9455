"""How the cloud aggregator's cost grows with the number of edge trainers N.

    python benchmarks/bench_aggregator.py [--sizes 4,16,64,256,1024] [--rounds 5] [--strategy density] [--quick]

For each N, in one run on this machine:
1. a real aggregator process (``python -m deploy.cli aggregator``, quorum = expected trainers = N) over an
   embedded Zenoh router on 127.0.0.1, and this process playing N synthetic edge trainers: N liveliness
   tokens ``ducf/alive/trainer/t{i}``, and for every RoundStart N LocalUpdates that pass the aggregator's
   checks (the round's run id and round, the global weights plus fixed noise of σ = 0.01, densities
   300/900/1500/2100, plausible samples and loss, federation.local_steps steps). Per round, medians over
   ``--rounds``:
   * latency: RoundStart seen here → GlobalModel of that round seen here;
   * send: RoundStart seen → the N-th update put (what this process spends encoding N updates);
   * the aggregator's own ``rounds[].seconds`` (its --stats: the tick of its core that starts the round →
     the tick that closes it, the wait for the N updates included) and, from its JSON log, ``tail``: last
     ``update_received`` → ``round_aggregated`` (up to 20 ms until the next tick, then weights, norms,
     aggregation, checkpoint with fsync, publication);
   * updates/s = N / latency, the aggregator's peak resident memory (VmHWM) and the updates it refused
     (0 unless the synthetic ones look dishonest).
2. The aggregator logs no pure aggregation time, so ``make_strategy(s).aggregate_fit`` is timed here, in
   process, on N synthetic models of the policy's real shapes for s = density, median, trimmed_mean
   (its outcome includes the N update norms of the round's record), beside those N norms alone (median
   of ``--repeats``).

``--quick`` (N = 4 and 16, 2 rounds, 2 repeats) is a smoke run that tests/integration/test_benchmarks_quick.py
runs, not a measurement.
"""

from __future__ import annotations

import argparse
import json
import queue
import shutil
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import zenoh

from _common import ROOT, machine, print_table, proc_kb  # puts the repository on sys.path

from cloud_aggregator.strategies import FitResult, make_strategy, update_norm
from common import keys
from common.codec import decode, encode, weights_to_wire
from common.config import load_config
from common.messages import GlobalModel, LocalUpdate, RoundStart
from common.policy import expected_shapes, initial_arrays
from common.zenoh_session import embedded_router, free_tcp_port, make_config

DENSITIES = (300.0, 900.0, 1500.0, 2100.0)
NOISE = 0.01  # σ of each synthetic trainer's fixed offset from the global weights
AGGREGATE_STRATEGIES = ("density", "median", "trimmed_mean")


class SyntheticTrainers:
    """N honest-looking edge trainers t0 … t{N-1}: each one's local model is the global model plus its own
    fixed noise; its density cycles 300/900/1500/2100, its samples and loss are plausible constants."""

    def __init__(self, n: int, hidden: int, local_steps: int, seed: int = 0) -> None:
        rng = np.random.default_rng(seed)
        shapes = expected_shapes(hidden)
        self.names = [f"t{i}" for i in range(n)]
        self.noise = [{k: rng.normal(0, NOISE, s).astype(np.float32) for k, s in shapes.items()} for _ in range(n)]
        self.densities = [DENSITIES[i % len(DENSITIES)] for i in range(n)]
        self.samples = [int(rng.integers(5_000, 50_000)) for _ in range(n)]
        self.losses = [float(rng.uniform(0.005, 0.05)) for _ in range(n)]
        self.local_steps = local_steps

    def local_models(self, global_arrays: dict[str, np.ndarray]) -> list[dict[str, np.ndarray]]:
        return [{k: global_arrays[k] + noise[k] for k in global_arrays} for noise in self.noise]

    def fit_results(self, global_arrays: dict[str, np.ndarray]) -> list[FitResult]:
        """What the aggregator would hold after collecting every update of a round."""
        return [FitResult(x, arrays, d, s, loss) for x, arrays, d, s, loss in
                zip(self.names, self.local_models(global_arrays), self.densities, self.samples, self.losses)]

    def updates(self, start: RoundStart) -> list[tuple[str, bytes]]:
        """(key, payload) of every trainer's LocalUpdate for the round ``start`` opens."""
        global_arrays = {k: np.frombuffer(t.data, dtype="<f4").reshape(t.shape) for k, t in start.weights.tensors.items()}
        out = []
        for r in self.fit_results(global_arrays):
            msg = LocalUpdate(run_id=start.run_id, round=start.round, intersection=r.intersection,
                              weights=weights_to_wire(r.arrays), density=r.density, samples=r.samples,
                              train_loss=r.train_loss, steps=self.local_steps, state_features=start.state_features)
            out.append((keys.cloud_update(r.intersection), encode(msg)))
        return out


def client_session(endpoint: str) -> zenoh.Session:
    cfg = load_config(None, {"zenoh.connect": [endpoint]})
    return zenoh.open(make_config(cfg.zenoh, connect_timeout_s=10))


def aggregator_log(path: Path) -> dict[int, dict]:
    """Per round, from the aggregator's JSON log: the ts of its last update_received and of its round_aggregated."""
    rounds: dict[int, dict] = {}
    for line in path.read_text().splitlines():
        try:
            rec = json.loads(line)
        except ValueError:
            continue  # zenoh's own lines
        if rec.get("event") in ("update_received", "round_aggregated"):
            rounds.setdefault(rec["round"], {})[rec["event"]] = rec["ts"]  # the last update_received wins
    return rounds


def play_rounds(session: zenoh.Session, events: queue.Queue, fleet: SyntheticTrainers, rounds: int, pid: int,
                timeout_s: float) -> tuple[list[dict], int]:
    """Answer every RoundStart with the fleet's updates until ``rounds`` GlobalModels came back; per round
    the latency seen here, and the aggregator's peak resident memory (kB) after its last round."""
    measured, opened, peak_kb = [], {}, 0
    while len(measured) < rounds:
        seen, kind, payload = events.get(timeout=timeout_s)
        if kind == "round":
            start = decode(payload, RoundStart)
            for key, data in fleet.updates(start):
                session.put(key, data, congestion_control=zenoh.CongestionControl.BLOCK)
            opened[start.round] = (seen, time.perf_counter())
        elif (model := decode(payload, GlobalModel)).round in opened:
            started, sent = opened.pop(model.round)
            measured.append({"round": model.round, "latency_s": seen - started, "send_s": sent - started})
            peak_kb = max(peak_kb, proc_kb(pid, "VmHWM") or 0)
    return measured, peak_kb


def measure(n: int, rounds: int, strategy: str, timeout_s: float) -> dict:
    """One aggregator process against N synthetic trainers for ``rounds`` rounds."""
    cfg = load_config(None)
    fleet = SyntheticTrainers(n, cfg.learning.hidden, cfg.federation.local_steps)
    tmp = Path(tempfile.mkdtemp(prefix=f"bench_aggregator_{n}_"))
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    events: queue.Queue = queue.Queue()
    sets = {"federation.rounds": rounds, "federation.expected_trainers": n, "federation.quorum": n,
            "federation.strategy": strategy, "federation.checkpoint_dir": tmp / "checkpoints",
            "federation.round_deadline_s": timeout_s, "limits.max_trainers": max(n, cfg.limits.max_trainers)}
    argv = [sys.executable, "-m", "deploy.cli", "aggregator", "--connect", endpoint, "--stats", str(tmp / "stats.json"),
            "--log-json", *(a for k, v in sets.items() for a in ("--set", f"{k}={v}"))]
    with embedded_router([endpoint]):
        session = client_session(endpoint)
        handles = [session.declare_subscriber(key, lambda s, kind=kind: events.put((time.perf_counter(), kind, s.payload.to_bytes())))
                   for key, kind in ((keys.CLOUD_ROUND, "round"), (keys.cloud_model(), "model"))]
        handles += [session.liveliness().declare_token(keys.alive(keys.ROLE_ET, x)) for x in fleet.names]
        with open(tmp / "aggregator.log", "wb") as log:
            proc = subprocess.Popen(argv, cwd=ROOT, stdout=log, stderr=subprocess.STDOUT)
        try:
            measured, peak_kb = play_rounds(session, events, fleet, rounds, proc.pid, timeout_s)
            proc.wait(timeout=60)
        except queue.Empty:
            raise RuntimeError(f"N={n}: no round message for {timeout_s} s; see {tmp / 'aggregator.log'}") from None
        finally:
            if proc.poll() is None:
                proc.terminate()
                proc.wait(15)
            for h in handles:
                h.undeclare()
            session.close()
    stats = json.loads((tmp / "stats.json").read_text())
    logged = aggregator_log(tmp / "aggregator.log")
    tails = [logged[r["round"]]["round_aggregated"] - logged[r["round"]]["update_received"] for r in measured]
    shutil.rmtree(tmp)  # kept only when something failed
    latency = statistics.median(r["latency_s"] for r in measured)
    return {"n": n, "rounds": measured, "latency_s": latency, "send_s": statistics.median(r["send_s"] for r in measured),
            "aggregator_round_s": statistics.median(r["seconds"] for r in stats["rounds"]),
            "tail_s": statistics.median(tails), "updates_per_s": n / latency, "aggregator_peak_mb": peak_kb / 1024,
            "refused": sum(stats["rejected"].values())}


def time_aggregation(n: int, repeats: int) -> dict:
    """Median seconds of aggregate_fit per strategy (norms included), and of the N update norms alone, on N
    models of the real shapes."""
    cfg = load_config(None)
    global_arrays = initial_arrays(cfg.learning.seed, cfg.learning.hidden)
    results = SyntheticTrainers(n, cfg.learning.hidden, cfg.federation.local_steps).fit_results(global_arrays)
    timed = {name: lambda s=make_strategy(name): s.aggregate_fit(global_arrays, results, cfg.federation.server_lr)
             for name in AGGREGATE_STRATEGIES}
    timed["update_norms"] = lambda: [update_norm(global_arrays, r.arrays) for r in results]
    out = {"n": n}
    for name, fn in timed.items():
        fn()  # warm up: the first call pays for numpy's lazy set-up
        seconds = []
        for _ in range(repeats):
            start = time.perf_counter()
            fn()
            seconds.append(time.perf_counter() - start)
        out[name] = statistics.median(seconds)
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--sizes", default="4,16,64,256,1024", help="numbers of synthetic trainers N, comma-separated")
    parser.add_argument("--rounds", type=int, default=5, help="rounds per N (the medians are over these)")
    parser.add_argument("--strategy", default="density", help="federation.strategy of the aggregator process")
    parser.add_argument("--repeats", type=int, default=5, help="repeats of each in-process aggregate_fit timing")
    parser.add_argument("--timeout", type=float, default=120.0, help="seconds to wait for any one round")
    parser.add_argument("--out", type=Path, help="also write the results here as JSON")
    parser.add_argument("--quick", action="store_true", help="N = 4 and 16, 2 rounds, 2 repeats: a smoke run, not a measurement")
    args = parser.parse_args()
    if args.quick:
        args.sizes, args.rounds, args.repeats = "4,16", 2, 2
    sizes = [int(s) for s in args.sizes.split(",")]

    print(machine())
    wire = [measure(n, args.rounds, args.strategy, args.timeout) for n in sizes]
    print(f"\naggregator process, strategy {args.strategy}, medians over {args.rounds} rounds "
          "(latency: RoundStart seen → GlobalModel seen, by the process playing the N trainers)\n")
    print_table(["N", "round latency (s)", "send N updates (s)", "aggregator rounds[].seconds", "tail: last update → aggregated (s)",
                 "updates/s", "aggregator peak RSS (MB)", "refused"],
                [[w["n"], f"{w['latency_s']:.3f}", f"{w['send_s']:.3f}", f"{w['aggregator_round_s']:.3f}", f"{w['tail_s']:.3f}",
                  f"{w['updates_per_s']:,.0f}", f"{w['aggregator_peak_mb']:.0f}", w["refused"]] for w in wire])

    local = [time_aggregation(n, args.repeats) for n in sizes]
    print(f"\naggregate_fit in process on N models of the real shapes, median of {args.repeats} (ms)\n")
    print_table(["N", *AGGREGATE_STRATEGIES, "N update norms"],
                [[a["n"], *(f"{a[name] * 1e3:.2f}" for name in (*AGGREGATE_STRATEGIES, "update_norms"))] for a in local])
    if args.out:
        args.out.write_text(json.dumps({"machine": machine(), "aggregator": wire, "aggregate_fit_s": local}, indent=1))


if __name__ == "__main__":
    main()
