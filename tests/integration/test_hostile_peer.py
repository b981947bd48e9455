"""A short federation over real processes while a hostile client (`ducf chaos`) attacks every DUCF key it sees."""

from __future__ import annotations

import subprocess
import sys
import threading

import numpy as np
import pytest

from common.codec import wire_to_arrays
from common.model_file import read_model_message
from common.zenoh_session import free_tcp_port
from deploy.launcher import run_up
from deploy.watcher import TrafficWatcher
from tests.integration.harness import FAST, refused, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")


def test_federation_survives_a_hostile_peer(tmp_path):
    port = free_tcp_port()
    watcher = TrafficWatcher()
    chaos: dict = {}

    def attack() -> None:
        wait_for(lambda: watcher.messages.get("VI->ET", 0) > 50, 60, "live traffic to copy")
        chaos["run"] = subprocess.run(
            [sys.executable, "-m", "deploy.cli", "chaos", "--connect", f"tcp/127.0.0.1:{port}", "--count", "1500",
             "--seconds", "40", "--rate", "150", "--seed", "7"], capture_output=True, text=True, timeout=120)

    thread = threading.Thread(target=attack, daemon=True)
    thread.start()
    # 8 short rounds: the federation outlives the attack (1,500 messages at 150 a second), so every kind the
    # peer learns is copied while the tier that takes it is still there
    summary = run_up([("A", 300.0), ("B", 2100.0)], tmp_path, [*FAST, "federation.rounds=8"], port=port,
                     evaluate_seconds=40, evaluate_seeds=2, progress=False, watcher=watcher)
    thread.join(130)
    run = chaos["run"]
    assert run.returncode == 0, run.stderr[-2000:]
    sent = dict(item.split("=") for item in run.stdout.split())
    assert int(sent["extreme"]) + int(sent["garbage"]) >= 300, run.stdout
    attacked = set(sent["kinds"].split(","))  # each key kind the peer learned got about 1/len(attacked) of its messages

    assert sorted({r["round"] for r in summary["rounds"]}) == list(range(8))  # every round completed
    assert all(code == 0 for code in summary["exit_codes"].values()), summary["exit_codes"]
    stats = {name: __import__("json").loads((tmp_path / "stats" / f"{name}.json").read_text())
             for name in ("aggregator", "trainer-A", "trainer-B", "vehicle-A", "vehicle-B")}
    assert refused(stats["trainer-A"], "experience") + refused(stats["trainer-B"], "experience") > 0
    assert refused(stats["trainer-A"], "clock") + refused(stats["trainer-B"], "clock") > 0
    if "ducf/cloud/round" in attacked:
        assert refused(stats["trainer-A"], "round_start") + refused(stats["trainer-B"], "round_start") > 0
    if attacked & {"ducf/cloud/update/A", "ducf/cloud/update/B"}:
        assert refused(stats["aggregator"], "local_update") > 0
    if attacked & {"ducf/edge/A/threshold", "ducf/edge/B/threshold"}:
        assert refused(stats["vehicle-A"], "threshold") + refused(stats["vehicle-B"], "threshold") > 0
    for x in ("A", "B"):
        assert stats[f"trainer-{x}"]["run_id"] == stats["aggregator"]["run_id"]  # nobody was moved to a forged run
        assert stats[f"trainer-{x}"]["last_round"] == 7

    final = read_model_message(summary["global_model"])  # the aggregator's checkpoint, not the wire
    arrays = wire_to_arrays(final.weights)
    assert all(np.isfinite(a).all() and np.abs(a).max() < 100 for a in arrays.values())
    assert final.run_id == stats["aggregator"]["run_id"]
    mixed = [row for row in summary["evaluation"] if row["mode"] == "model+rule"]
    assert mixed and all(row["collided"] == 0 for row in mixed)
