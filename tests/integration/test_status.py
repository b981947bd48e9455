"""`ducf status` lists every node of a running `ducf up`; stopping `ducf up` stops every tier."""

from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import time

import pytest

from common.zenoh_session import free_tcp_port
from tests.integration.harness import FAST, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")


def status(endpoint: str, *expect: str) -> subprocess.CompletedProcess:
    args = [a for e in expect for a in ("--expect", e)]
    return subprocess.run([sys.executable, "-m", "deploy.cli", "status", "--connect", endpoint, "--json", "--timeout", "2", *args],
                          capture_output=True, text=True, timeout=60)


def send_garbage(endpoint: str) -> None:
    from common import keys
    from common.config import ZenohParams
    from common.zenoh_session import open_session

    with open_session(ZenohParams(connect=(endpoint,))) as session:
        time.sleep(1.0)  # a new session drops puts until it has learned the trainer's subscription
        for payload in (b"garbage", b"\x00" * 118):
            session.put(keys.experience("A", "intruder"), payload)
        time.sleep(0.5)


def children_of(pid: int) -> list[int]:
    out = subprocess.run(["pgrep", "-P", str(pid)], capture_output=True, text=True).stdout.split()
    return [int(p) for p in out]


def test_status_shows_every_node_of_a_running_up(tmp_path):
    port = free_tcp_port()
    endpoint = f"tcp/127.0.0.1:{port}"
    sets = [a for s in FAST for a in ("--set", s)]
    up = subprocess.Popen([sys.executable, "-m", "deploy.cli", "up", "--intersections", "A=900,B=1500", "--rounds", "1000",
                           "--port", str(port), "--evaluate-seconds", "0", "--out", str(tmp_path), *sets],
                          stdout=subprocess.DEVNULL, stderr=subprocess.PIPE, text=True)
    try:
        tiers = ["aggregator/cloud", "trainer/A", "trainer/B", "vehicle/A", "vehicle/B"]
        wait_for(lambda: status(endpoint, *tiers).returncode == 0, 90, "all five nodes to be alive", poll_s=1.0)
        result = status(endpoint, *tiers)
        rows = {(r["role"], r["id"]): r for r in json.loads(result.stdout)}
        assert set(rows) == {tuple(t.split("/")) for t in tiers}
        wait_for(lambda: (json.loads(status(endpoint).stdout) or [{}])[0].get("round") is not None, 60, "a round", poll_s=1.0)
        rows = {(r["role"], r["id"]): r for r in json.loads(status(endpoint).stdout)}
        assert rows[("aggregator", "cloud")]["round"] >= 0 and rows[("aggregator", "cloud")]["model_version"] >= 1
        assert rows[("trainer", "A")]["model_version"] >= 1 and rows[("trainer", "A")]["intersection"] == "A"
        assert all(r["refused"] == {} for r in rows.values())  # every daemon answers for its counters
        send_garbage(endpoint)

        def trainer_a_refused() -> dict:
            return {(r["role"], r["id"]): r for r in json.loads(status(endpoint).stdout)}[("trainer", "A")]["refused"]
        wait_for(lambda: sum(trainer_a_refused().values()) >= 2, 30, "the refusals in ducf status", poll_s=1.0)
        text = subprocess.run([sys.executable, "-m", "deploy.cli", "status", "--connect", endpoint, "--timeout", "2"],
                              capture_output=True, text=True, timeout=60).stdout
        assert "trainer     A" in text and "refused=" in text and "experience:wire_version=1" in text
        missing = status(endpoint, "trainer/Z")
        assert missing.returncode == 1 and "trainer/Z" in missing.stderr
        tier_pids = children_of(up.pid)
        assert len(tier_pids) == 5
    finally:
        up.send_signal(signal.SIGTERM)
        code = up.wait(timeout=60)
    assert code == 130 and "every tier was stopped" in up.stderr.read()
    for pid in tier_pids:  # no orphans
        assert not os.path.exists(f"/proc/{pid}") or open(f"/proc/{pid}/stat").read().split()[2] == "Z"
