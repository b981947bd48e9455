"""Experience on the wire: bytes against raw float32, VI→ET throughput against raw Zenoh, store ingestion.

    python benchmarks/bench_wire.py [--messages 50000] [--repeats 3] [--quick]

Side by side in one run, medians of ``--repeats``:
1. bytes of one experience record against the raw float32 bytes of its content (24 state values,
   the rule's action, the loss) and against the msgpack map of experience schema 1;
2. throughput from a publishing process to a subscribing process through an embedded router on
   127.0.0.1, each message on its own per-vehicle key: raw zenoh-python (put of 118 bytes, the
   subscriber only counts) against DUCF (records built with ``experience_records``, the subscriber is
   the trainer's own ``on_experience`` + ``drain_inbox`` into a real SQLite store, values validated);
3. store ingestion: experiences per second through ``drain_inbox`` (validation + one transaction).

The records carry the default config's state layout (``state.features``), the one a default trainer
accepts; every message the subscriber refuses is counted and printed, and the run fails (exit 1) when
any experience was lost or refused, since the figures would then measure refusals. ``--quick`` (2,000
messages, one repeat) is a smoke run that tests/integration/test_benchmarks_quick.py runs, not a
measurement.
"""

from __future__ import annotations

import argparse
import json
import statistics
import subprocess
import sys
import tempfile
import time
from pathlib import Path

import msgpack
import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))

from common import keys  # noqa: E402
from common.config import load_config  # noqa: E402
from common.messages import EXPERIENCE_RECORD, experience_records  # noqa: E402

VEHICLES = 40  # vehicles of one step at 2100 veh/lane/h
FEATURES = load_config().state.features  # the layout a default trainer accepts (its wire version byte)


def sizes() -> dict:
    rec = experience_records(np.linspace(-3, 150, 24), [0.5], [0.01], 12.3, 3)
    schema1 = msgpack.packb({"schema_version": 1, "kind": "experience", "intersection": "A", "vehicle_id": "e0v123",
                             "state": rec["values"][0, :24].tobytes(), "rule_action": 0.5, "model_version": 3,
                             "sim_time": 12.3, "loss": 0.01}, use_bin_type=True)
    content = 26 * 4
    return {"record_bytes": EXPERIENCE_RECORD.itemsize, "content_bytes": content,
            "ratio": EXPERIENCE_RECORD.itemsize / content, "schema1_msgpack_bytes": len(schema1)}


SUBSCRIBER = r"""
import json, sys, time, tempfile, zenoh
sys.path.insert(0, sys.argv[4])
from common import keys
mode, endpoint, n = sys.argv[1], sys.argv[2], int(sys.argv[3])
refused = lambda: 0
conf = zenoh.Config()
conf.insert_json5("mode", '"client"'); conf.insert_json5("connect/endpoints", f'["{endpoint}"]')
conf.insert_json5("scouting/multicast/enabled", "false")
s = zenoh.open(conf)
count = [0]
first = [None]
if mode == "raw":
    def cb(sample):
        if first[0] is None: first[0] = time.perf_counter()
        count[0] += 1
    sub = s.declare_subscriber(keys.experience_all("A"), cb)
    done = lambda: count[0]
else:
    from common.bus import ZenohBus
    from common.config import load_config
    from common.runtime import StopFlag
    from edge_trainer.daemon import EdgeTrainer
    cfg = load_config(None, [f"store.path={tempfile.mkdtemp()}", "limits.max_inbox=10000000", "store.max_records=10000000"])
    bus = ZenohBus(s)  # the trainer's own port: what it receives is what the daemon receives
    t = EdgeTrainer(cfg, bus, "A", 2100.0, StopFlag(install=False))
    def cb(message):
        if first[0] is None: first[0] = time.perf_counter()
        t.on_experience(message)
    sub = bus.subscribe(keys.experience_all("A"), cb)
    done = lambda: t.received
    refused = lambda: sum(t.rejects.counts.values())
print("ready", flush=True)
deadline = time.monotonic() + 120
while done() + refused() < n and time.monotonic() < deadline:
    if mode != "raw": t.drain_inbox()
    time.sleep(0.002)
end = time.perf_counter()
reasons = dict(t.rejects.counts) if mode != "raw" else {}
print(json.dumps({"received": done(), "refused": reasons, "seconds": end - first[0] if first[0] else -1}), flush=True)
s.close()
"""


def throughput(mode: str, n: int) -> dict:
    """Messages per second from this process to a subscriber process, each on its own vehicle key."""
    import zenoh

    from common.zenoh_session import embedded_router, free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    with embedded_router([endpoint]):
        sub = subprocess.Popen([sys.executable, "-c", SUBSCRIBER, mode, endpoint, str(n), str(ROOT)],
                               stdout=subprocess.PIPE, text=True)
        assert sub.stdout.readline().strip() == "ready"
        conf = zenoh.Config()
        conf.insert_json5("mode", '"client"')
        conf.insert_json5("connect/endpoints", json.dumps([endpoint]))
        conf.insert_json5("scouting/multicast/enabled", "false")
        pub = zenoh.open(conf)
        time.sleep(0.5)  # let the subscription propagate
        block = zenoh.CongestionControl.BLOCK
        rng = np.random.default_rng(0)
        states = rng.uniform(0, 1, (VEHICLES, 24))  # plausible: the trainer validates them
        vids = [f"e0v{i}" for i in range(100_000)]
        raw = experience_records(states[:1], [0.5], None, 1.0, 0, FEATURES).tobytes()
        size = EXPERIENCE_RECORD.itemsize
        start = time.perf_counter()
        sent = 0
        while sent < n:
            if mode == "raw":
                for j in range(min(VEHICLES, n - sent)):
                    pub.put(keys.experience("A", vids[sent + j]), raw, congestion_control=block)
            else:
                data = experience_records(states, np.zeros(VEHICLES), None, sent / 400.0, 1, FEATURES).tobytes()
                for j in range(min(VEHICLES, n - sent)):
                    pub.put(keys.experience("A", vids[sent + j]), data[j * size:(j + 1) * size], congestion_control=block)
            sent += VEHICLES
        publish_s = time.perf_counter() - start
        out = json.loads(sub.communicate(timeout=150)[0].strip().splitlines()[-1])
        pub.close()
    return {"mode": mode, "sent": n, "received": out["received"], "refused": out["refused"], "publish_s": publish_s,
            "msgs_per_s": out["received"] / max(out["seconds"], publish_s)}


def ingestion(n: int) -> float:
    """Experiences per second through the trainer's drain_inbox (vectorized checks + one SQLite transaction)."""
    from common.config import load_config
    from common.runtime import StopFlag
    from edge_trainer.daemon import EdgeTrainer

    cfg = load_config(None, [f"store.path={tempfile.mkdtemp()}", "limits.max_inbox=10000000", "store.max_records=10000000"])
    trainer = EdgeTrainer(cfg, None, "A", 2100.0, StopFlag(install=False))
    states = np.random.default_rng(1).uniform(0, 1, (n, 24))
    data = experience_records(states, np.zeros(n), None, 5.0, 1, FEATURES).tobytes()
    size = EXPERIENCE_RECORD.itemsize
    for i in range(n):
        trainer.enqueue([f"v{i}"], data[i * size:(i + 1) * size])
    start = time.perf_counter()
    trainer.drain_inbox()
    seconds = time.perf_counter() - start
    if len(trainer.store) != n:
        raise SystemExit(f"ingestion stored {len(trainer.store)} of {n} experiences (refused: {dict(trainer.rejects.counts)})")
    trainer.store.close()
    return n / seconds


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--messages", type=int, default=50_000)
    parser.add_argument("--repeats", type=int, default=3)
    parser.add_argument("--quick", action="store_true", help="2,000 messages, one repeat: a smoke run, not a measurement")
    args = parser.parse_args()
    if args.quick:
        args.messages, args.repeats = 2_000, 1
    result = {"sizes": sizes()}
    runs = {"raw": [], "ducf": []}
    for _ in range(args.repeats):
        for mode in ("raw", "ducf"):
            runs[mode].append(throughput(mode, args.messages))
    result["throughput"] = {m: {"median_msgs_per_s": statistics.median(r["msgs_per_s"] for r in rs),
                                "lost": [r["sent"] - r["received"] for r in rs],
                                "refused": [r["refused"] for r in rs]} for m, rs in runs.items()}
    result["throughput"]["ducf_over_raw"] = result["throughput"]["ducf"]["median_msgs_per_s"] / result["throughput"]["raw"]["median_msgs_per_s"]
    result["ingestion_exp_per_s"] = statistics.median(ingestion(args.messages) for _ in range(args.repeats))
    s = result["sizes"]
    print(f"experience record: {s['record_bytes']} B for {s['content_bytes']} B of float32 content = {s['ratio']:.2f}x "
          f"(schema-1 msgpack map: {s['schema1_msgpack_bytes']} B)")
    t = result["throughput"]
    print(f"VI->ET, separate processes, per-vehicle keys: raw zenoh {t['raw']['median_msgs_per_s']:,.0f} msg/s, "
          f"DUCF {t['ducf']['median_msgs_per_s']:,.0f} msg/s = {t['ducf_over_raw']:.0%} of raw "
          f"(lost: raw {t['raw']['lost']}, DUCF {t['ducf']['lost']})")
    print(f"store ingestion (drain_inbox: validation + one transaction): {result['ingestion_exp_per_s']:,.0f} exp/s")
    print(json.dumps(result))
    if any(t[m]["lost"] != [0] * args.repeats for m in ("raw", "ducf")):
        raise SystemExit(f"experience was lost or refused: {t['ducf']['refused']}")


if __name__ == "__main__":
    main()
