"""The launcher's pure parts: restart backoff, supervision of fake tiers, distinct rounds, merged stats,
the TrafficWatcher's bounds and refusals, and the summary's tables."""

from __future__ import annotations

import io
import sys
from contextlib import redirect_stdout
from types import SimpleNamespace

import msgpack
import numpy as np
import pytest

from common.codec import encode, weights_to_wire
from common.messages import EdgeMetrics, GlobalModel, LocalUpdate, RoundStart
from common.policy import expected_shapes
from common.stats import RoundRecord, TierReport, TrainerStats, VehicleStats
from deploy.launcher import (
    Processes,
    Tier,
    backoff_s,
    by_round,
    completed_rounds,
    describe_exit,
    merge_incarnations,
    supervise,
)
from deploy.watcher import TrafficWatcher

SHAPES = expected_shapes(4)


def wire(cls, **fields):
    """A message of `cls`, with a run id where the schema has one."""
    if "run_id" in cls.model_fields:
        fields.setdefault("run_id", "0123456789abcdef")
    return cls(**fields)


def weights(value: float = 0.0, shapes=SHAPES):
    return weights_to_wire({n: np.full(s, value, np.float32) for n, s in shapes.items()})


def sample(key: str, payload: bytes):
    """What the watcher reads of a zenoh.Sample."""
    return SimpleNamespace(key_expr=key, payload=SimpleNamespace(to_bytes=lambda: payload))


def global_model(r: int, version: int | None = None, value: float = 0.0) -> bytes:
    return encode(wire(GlobalModel, round=r, version=r + 1 if version is None else version, weights=weights(value),
                       strategy="density"))


def metrics(x: str, episode: int = 0) -> bytes:
    return encode(wire(EdgeMetrics, intersection=x, episode=episode, sim_time=6.0, vehicles=10, collided=0,
                       collision_ratio=0.0, mean_velocity=12.0, discomfort_sum=1.0, discomfort_per_step=0.1, waiting=0,
                       generated=100, uploaded=90, discarded=10, bytes_sent=1000))


def update(x: str, r: int, shapes=SHAPES) -> bytes:
    return encode(wire(LocalUpdate, round=r, intersection=x, weights=weights(1.0, shapes), density=300.0, samples=5,
                       train_loss=0.1, steps=60))


# ---------------------------------------------------------------- restarts


def test_backoff_doubles_from_half_a_second_and_is_capped():
    assert [backoff_s(k) for k in range(7)] == [0.5, 1, 2, 4, 8, 8, 8]
    assert backoff_s(10_000) == 8  # no overflow however many restarts
    assert [backoff_s(k, base_s=0.1, cap_s=0.3) for k in range(4)] == [0.1, 0.2, 0.3, 0.3]


def test_exit_codes_are_described_with_signal_names():
    assert [describe_exit(c) for c in (0, 1, -9, -15, None)] == ["0", "1", "SIGKILL", "SIGTERM", "-"]


def fake_tier(procs: Processes, name: str, script: str) -> None:
    """A tier whose process is `python -c script` (it sees its stats path as argv[1])."""
    stats = procs.out / "stats" / f"{name}.json"
    stats.parent.mkdir(parents=True, exist_ok=True)
    procs.tiers[name] = tier = Tier(name, [sys.executable, "-c", script, str(stats)], stats)
    procs._spawn(tier)


# each run appends a line to a counter file next to the stats file; the script's behaviour depends on it
RUN = "import json, os, sys, time; p = sys.argv[1]; c = p + '.runs'; open(c, 'a').write('x'); n = len(open(c).read())\n"


def test_supervise_restarts_a_dying_tier_with_the_same_argv_and_keeps_each_runs_stats(tmp_path):
    started = []
    procs = Processes(tmp_path, "tcp/127.0.0.1:1", [], None, on_start=lambda name, pid: started.append(name))
    # run 1 writes stats and exits 3, run 2 is killed by a signal without stats, run 3 stays up
    fake_tier(procs, "trainer-A", RUN
              + "if n == 1: json.dump({'role': 'trainer', 'received': 5, 'rejected': {'experience:schema': 2}}, open(p, 'w')); sys.exit(3)\n"
              + "if n == 2: os.kill(os.getpid(), 9)\n"
              + "json.dump({'role': 'trainer', 'received': 7, 'rejected': {'experience:schema': 1}}, open(p, 'w')); time.sleep(30)")
    fake_tier(procs, "vehicle-A", RUN + "sys.exit(0)")  # finite episodes: done, never restarted
    fake_tier(procs, "aggregator", RUN + "time.sleep(2.5)")
    argv = list(procs.tiers["trainer-A"].argv)
    try:
        code, gave_up = supervise(procs, TrafficWatcher(), rounds=1, progress=False, max_restarts=3, poll_s=0.05)
    finally:
        procs.stop_all()
    assert (code, gave_up) == (0, None)
    tier = procs.tiers["trainer-A"]
    assert tier.argv == argv and tier.restarts == 2 and tier.exits == [3, -9]
    assert started.count("trainer-A") == 3 and started.count("vehicle-A") == 1 and procs.tiers["vehicle-A"].restarts == 0
    runs = procs.incarnations("trainer-A")
    assert runs[0]["received"] == 5 and runs[1] is None and runs[2]["received"] == 7
    assert (tmp_path / "stats" / "trainer-A.0.json").exists()  # the first run's file is kept beside
    merged = merge_incarnations(runs)
    assert isinstance(merged, TrainerStats) and merged.received == 12 and merged.rejected == {"experience:schema": 3}
    report = procs.tier_report("trainer-A", final=0)
    assert report == TierReport(restarts=2, exits=[3, -9], final=0, stats_missing=1)


def test_supervise_gives_up_after_max_restarts_and_stops_the_aggregator(tmp_path, caplog):
    procs = Processes(tmp_path, "tcp/127.0.0.1:1", [], None)
    fake_tier(procs, "vehicle-B", RUN + "sys.exit(1)")
    fake_tier(procs, "aggregator", "import signal, sys, time; signal.signal(signal.SIGTERM, lambda *a: sys.exit(0)); time.sleep(60)")
    try:
        with caplog.at_level("INFO", logger="ducf.up"):
            code, gave_up = supervise(procs, TrafficWatcher(), rounds=1, progress=False, max_restarts=1, poll_s=0.05)
    finally:
        procs.stop_all()
    assert gave_up == "vehicle-B" and code == 0  # the aggregator was stopped (SIGTERM → exit 0)
    assert procs.tiers["vehicle-B"].restarts == 1 and procs.tiers["vehicle-B"].exits == [1]
    events = [r.getMessage() for r in caplog.records]
    assert events.count("tier_restarted") == 1 and events.count("tier_gave_up") == 1
    restarted = next(r for r in caplog.records if r.getMessage() == "tier_restarted")
    assert restarted.fields == {"name": "vehicle-B", "exit": 1, "restarts": 1, "backoff_s": 0.5}


def test_max_restarts_0_stops_the_run_at_the_first_death(tmp_path):
    procs = Processes(tmp_path, "tcp/127.0.0.1:1", [], None)
    fake_tier(procs, "aggregator", RUN + "os.kill(os.getpid(), 9)")
    try:
        code, gave_up = supervise(procs, TrafficWatcher(), rounds=1, progress=False, max_restarts=0, poll_s=0.05)
    finally:
        procs.stop_all()
    assert (code, gave_up) == (-9, "aggregator") and procs.tiers["aggregator"].restarts == 0


# ---------------------------------------------------------------- rounds and stats


def test_global_models_count_distinct_rounds_and_the_newest_per_round_wins():
    w = TrafficWatcher()
    for r, value in ((0, 0.0), (1, 1.0), (1, 2.0), (2, 3.0), (1, 4.0)):  # a resumed aggregator republishes round 1
        w(sample("ducf/cloud/model", global_model(r, value=value)))
    assert [g.round for g in w.global_models] == [0, 1, 2] and w.rounds_seen() == [0, 1, 2]
    assert w.global_model_messages == 5 and w.current_round() == 3
    assert w.global_models[1].weights == weights(4.0) and w.global_models[-1].round == 2


def dumped(records: list[RoundRecord]) -> list[dict]:
    return [r.model_dump(exclude_unset=True) for r in records]


def test_completed_rounds_are_distinct_with_stubs_for_records_lost_with_a_killed_aggregator():
    given = [{"round": 0, "version": 1}, {"round": 2, "version": 3, "x": "old"}, {"round": 2, "version": 3, "x": "new"}]
    records = by_round([RoundRecord.model_validate(r) for r in given])
    assert dumped(records) == [{"round": 0, "version": 1}, {"round": 2, "version": 3, "x": "new"}]
    # the newest checkpoint says round 2 was aggregated: round 1's record was lost with a killed aggregator
    assert dumped(completed_rounds(records, 2)) == [
        {"round": 0, "version": 1}, {"round": 1, "seen_by": "checkpoint"}, {"round": 2, "version": 3, "x": "new"}]
    assert completed_rounds(records, None) == records
    assert dumped(completed_rounds([], 1)) == [{"round": 0, "seen_by": "checkpoint"}, {"round": 1, "seen_by": "checkpoint"}]


def update_record(r: int) -> dict:
    return {"round": r, "train_loss": 0.1, "samples": 5, "steps": 60, "train_steps_total": 60 * (r + 1), "bytes": 900}


def test_merged_stats_sum_counters_join_lists_and_survive_missing_files():
    assert merge_incarnations([None, None]) is None
    a = {"role": "trainer", "received": 10, "stored": 8, "train_steps": 60, "updates": [update_record(0)], "rejected": {"clock:schema": 1},
         "peak_rss_mb": 300.0}
    b = {"role": "trainer", "received": 5, "stored": 13, "train_steps": 120, "updates": [update_record(1)],
         "rejected": {"clock:schema": 2, "x:y": 1}, "peak_rss_mb": 200.0}
    m = merge_incarnations([a, None, b])
    assert (m.received, m.stored, m.train_steps) == (15, 13, 120)  # the store and its step count are one: the last process's
    assert [u.round for u in m.updates] == [0, 1] and m.rejected == {"clock:schema": 3, "x:y": 1} and m.peak_rss_mb == 300.0
    vehicle = merge_incarnations([{"role": "vehicle", "generated": 10, "uploaded": 8, "discarded": 2, "episodes": [{"episode": 0}]},
                                  {"role": "vehicle", "generated": 5, "uploaded": 5, "discarded": 0, "episodes": [{"episode": 0}]}])
    assert isinstance(vehicle, VehicleStats) and (vehicle.generated, vehicle.uploaded, vehicle.discarded) == (15, 13, 2)
    assert len(vehicle.episodes) == 2


def test_a_stats_file_that_fits_no_model_counts_as_missing(caplog):
    good = {"role": "trainer", "received": 4}
    with caplog.at_level("WARNING", logger="ducf.up"):
        m = merge_incarnations([good, {"role": "trainer", "received": "many"}])
    assert m.received == 4 and [r.getMessage() for r in caplog.records] == ["stats_unreadable"]


# ---------------------------------------------------------------- the watcher's bounds


def test_episodes_are_bounded_and_the_overflow_is_counted():
    w = TrafficWatcher(max_episodes=5)
    for i in range(12):
        w(sample("ducf/edge/A/metrics", metrics("A", episode=i)))
    assert len(w.episodes) == 5 and [m.episode for _, m in w.episodes] == [7, 8, 9, 10, 11]
    assert w.episodes.dropped == 7 and w.refusals() == {"episodes:over_bound": 7}
    assert w.by_kind["metrics"][0] == 12  # the counters still see every message


def test_rounds_beyond_the_run_are_refused_and_at_most_max_rounds_are_kept():
    w = TrafficWatcher(max_rounds=3)
    for r in range(10):
        w(sample("ducf/cloud/model", global_model(r)))
    assert w.rounds_seen() == [7, 8, 9]  # the lowest go first
    limited = TrafficWatcher().limit(rounds=4, intersections=["A"], shapes=SHAPES)
    for r in (0, 3, 4, 10**9):
        limited(sample("ducf/cloud/model", global_model(r)))
    assert limited.rounds_seen() == [0, 3] and limited.refusals() == {"global_model:round_out_of_range": 2}


def test_a_flood_of_valid_looking_messages_keeps_memory_bounded():
    w = TrafficWatcher(keep_payloads=True, max_payloads=4, max_episodes=4).limit(rounds=2, intersections=["A", "B"], shapes=SHAPES)
    round_start = encode(wire(RoundStart, round=1, weights=weights(), deadline_s=5.0, strategy="density", global_version=1))
    for i in range(50):
        w(sample("ducf/cloud/update/A", update("A", i % 2)))
        w(sample("ducf/cloud/round", round_start))
        w(sample("ducf/edge/A/metrics", metrics("A", i)))
        w(sample("ducf/cloud/model", global_model(i % 2)))
    assert len(w.updates) == len(w.round_starts) == len(w.episodes) == 4 and len(w.global_models) == 2
    assert w.refusals() == {"episodes:over_bound": 46, "round_starts:over_bound": 46, "updates:over_bound": 46}
    assert len(w.by_kind) == 4 and w.links()["ET->CA"]["messages"] == 50


@pytest.mark.parametrize(
    "key,payload,refusal",
    [
        ("ducf/edge/B/metrics", metrics("A"), "metrics:key_mismatch"),
        ("ducf/edge/Z/metrics", metrics("Z"), "metrics:unknown_intersection"),
        ("ducf/cloud/update/B", update("A", 0), "local_update:key_mismatch"),
        ("ducf/cloud/update/Z", update("Z", 0), "local_update:unknown_intersection"),
        ("ducf/cloud/update/A", update("A", 0, expected_shapes(8)), "local_update:wrong_shape"),
        ("ducf/cloud/model", encode(wire(GlobalModel, round=0, version=1, weights=weights(0.0, expected_shapes(8)), strategy="d")),
         "global_model:wrong_shape"),
    ],
)
def test_the_watcher_refuses_what_does_not_belong_to_the_run(key, payload, refusal):
    w = TrafficWatcher(keep_payloads=True).limit(rounds=4, intersections=["A", "B"], shapes=SHAPES)
    w(sample(key, payload))
    assert not w.episodes and not w.updates and not w.global_models
    assert w.refusals() == {refusal: 1}


def test_garbage_and_oversized_payloads_are_counted_not_kept():
    w = TrafficWatcher(max_payload_bytes=1000)
    w(sample("ducf/edge/A/metrics", b"\x00garbage"))
    w(sample("ducf/edge/A/metrics", msgpack.packb({"kind": "edge_metrics", "pad": "x" * 5000})))
    w(sample("ducf/cloud/model", global_model(0)))  # bigger than 1000 bytes
    w(sample("ducf/somewhere/else", b"ignored"))  # not on any link: not even counted
    assert not w.episodes and not w.global_models
    assert sum(w.refusals().values()) == 3 and sum(w.messages.values()) == 3


# ---------------------------------------------------------------- the printed summary


def test_print_summary_lists_restarts_and_refusals(tmp_path):
    from deploy.commands import print_summary

    summary = {
        "rounds": [{"round": 0}], "rounds_completed": 1, "strategy": "density", "discard_factor": 0.0, "wall_s": 1.0,
        "intersections": {}, "links": {}, "gave_up": None,
        "tiers": {"trainer-B": {"restarts": 1, "exits": [-9], "final": 0, "stats_missing": 1}},
        "refusals": {"trainer-B": {"experience:schema": 4}, "watcher": {}},
    }
    out = io.StringIO()
    with redirect_stdout(out):
        print_summary(summary, tmp_path)
    text = out.getvalue()
    assert "SIGKILL" in text and "trainer-B" in text and "refusals" in text and "experience:schema" in text
    summary["refusals"] = {"trainer-B": {}, "watcher": {}}
    out = io.StringIO()
    with redirect_stdout(out):
        print_summary(summary, tmp_path)
    assert "refusals" not in out.getvalue()
