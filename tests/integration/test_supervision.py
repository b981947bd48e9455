"""`ducf up` supervises its tiers: one killed with SIGKILL mid-round is restarted and the run still
finishes every round (a vehicle interactor, an edge trainer, the aggregator, one test each)."""

from __future__ import annotations

import logging
import os
import signal
import sqlite3
import threading
import time
from contextlib import closing

import pytest

from deploy.launcher import run_up
from deploy.watcher import TrafficWatcher
from tests.integration.harness import FAST, log_events

pytestmark = [pytest.mark.integration, pytest.mark.timeout(240), pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")
ROUNDS = 4
TIERS = ("aggregator", "trainer-A", "vehicle-A", "trainer-B", "vehicle-B")


class Killer:
    """Learns every tier's pid from `run_up(on_tier_start=…)`; once `ready()` holds (and `delay_s` more),
    calls `before_kill()` and SIGKILLs the victim's current process, once."""

    def __init__(self, victim: str, ready, delay_s: float = 0.1, before_kill=None, timeout_s: float = 90.0):
        self.victim, self.ready, self.delay_s, self.before_kill, self.timeout_s = victim, ready, delay_s, before_kill, timeout_s
        self.pids: dict[str, int] = {}
        self.killed_pid: int | None = None
        self.before: object = None
        self.error: BaseException | None = None
        self.done = threading.Event()
        self.thread = threading.Thread(target=self._run, daemon=True)

    def on_start(self, name: str, pid: int) -> None:
        self.pids[name] = pid
        if name == self.victim and self.thread.ident is None:  # its first start: watch for the moment to kill
            self.thread.start()

    def _run(self) -> None:
        try:
            deadline = time.monotonic() + self.timeout_s
            while not self.ready():
                if time.monotonic() > deadline or self.done.is_set():
                    return
                time.sleep(0.05)
            time.sleep(self.delay_s)
            if self.before_kill is not None:
                self.before = self.before_kill()
            self.killed_pid = self.pids[self.victim]
            os.kill(self.killed_pid, signal.SIGKILL)
        except BaseException as exc:  # noqa: BLE001 — re-raised in the test
            self.error = exc


def run_with_kill(tmp_path, caplog, victim: str, **killer_args):
    """The FAST federation (2 intersections, ROUNDS rounds) with `victim` killed once after round 0."""
    watcher = TrafficWatcher()
    killer = Killer(victim, lambda: len(watcher.rounds_seen()) >= 1, **killer_args)
    started = time.monotonic()
    with caplog.at_level(logging.INFO, logger="ducf.up"):
        try:
            summary = run_up([("A", 900.0), ("B", 1800.0)], tmp_path, [*FAST, f"federation.rounds={ROUNDS}"],
                             evaluate_seconds=0, progress=False, watcher=watcher, on_tier_start=killer.on_start)
        finally:
            killer.done.set()
    if killer.error is not None:
        raise killer.error
    print(f"{victim}: run took {time.monotonic() - started:.1f} s")
    assert killer.killed_pid is not None, f"{victim} was never killed"
    assert killer.pids[victim] != killer.killed_pid  # a new process took its place

    # every round completed, each counted once; the aggregator finished on its own
    assert watcher.rounds_seen() == list(range(ROUNDS))
    assert summary["rounds_completed"] == ROUNDS and [r["round"] for r in summary["rounds"]] == list(range(ROUNDS))
    assert summary["exit_codes"]["aggregator"] == 0 and summary["gave_up"] is None
    assert summary["tiers"][victim]["restarts"] == 1 and summary["tiers"][victim]["exits"] == [-signal.SIGKILL]
    for name in TIERS:
        assert name in summary["tiers"] and name in summary["refusals"]
        if name != victim:
            assert summary["tiers"][name]["restarts"] == 0 and summary["tiers"][name]["exits"] == [], name
    restarted = [r.fields for r in caplog.records if r.getMessage() == "tier_restarted"]
    assert restarted == [{"name": victim, "exit": -signal.SIGKILL, "restarts": 1, "backoff_s": 0.5}]
    started_event = {"aggregator": "aggregator_started"}.get(victim, f"{victim.split('-')[0]}_started")
    assert len(log_events(tmp_path / "logs" / f"{victim}.log", started_event)) == 2  # one log, appended across restarts
    return summary, killer


def count_experience(path) -> int:
    with closing(sqlite3.connect(f"file:{path}?mode=ro", uri=True, timeout=10)) as db:
        return db.execute("SELECT COUNT(*) FROM experience").fetchone()[0]


def test_a_killed_vehicle_interactor_is_restarted_and_every_round_completes(tmp_path, caplog):
    summary, _ = run_with_kill(tmp_path, caplog, "vehicle-A")
    assert summary["tiers"]["vehicle-A"]["stats_missing"] == 1  # the killed process wrote no stats
    assert summary["intersections"]["A"]["generated"] > 0  # the restarted one did
    resumed = log_events(tmp_path / "logs" / "vehicle-A.log", "clock_resumed")  # pacing goes on where training is
    assert len(resumed) == 1 and float(resumed[0]["sim_clock"]) == 0 and float(resumed[0]["trained"]) > 0
    assert summary["refusals"]["trainer-A"] == {}  # every clock, before and after the restart, was accepted


def test_a_killed_trainer_is_restarted_without_losing_acknowledged_experience(tmp_path, caplog):
    store = tmp_path / "experience" / "B.sqlite"
    summary, killer = run_with_kill(tmp_path, caplog, "trainer-B", before_kill=lambda: count_experience(store))
    assert killer.before > 0
    after = count_experience(store)
    assert after >= killer.before, (after, killer.before)  # every row committed before the kill is still there
    assert summary["intersections"]["B"]["stored"] == after
    starts = log_events(tmp_path / "logs" / "trainer-B.log", "trainer_started")
    assert len(starts) == 2 and int(starts[1]["stored"]) >= killer.before  # it reopened the same store


def test_a_killed_aggregator_resumes_from_its_checkpoint(tmp_path, caplog):
    run_with_kill(tmp_path, caplog, "aggregator")
    starts = log_events(tmp_path / "logs" / "aggregator.log", "aggregator_started")
    assert len(starts) == 2 and starts[0]["resumed_from_checkpoint"] == "None"
    resumed = int(starts[1]["resumed_from_checkpoint"])
    assert 0 <= resumed < ROUNDS - 1  # it was killed with rounds to go, and came back from a checkpoint
    assert int(starts[1]["resume_round"]) == resumed + 1
