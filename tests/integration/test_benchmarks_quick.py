"""Every benchmark the README quotes runs on this tree: each script's ``--quick`` mode as its own process
(as a reader would run it), checked for a zero exit and for the figures it prints — not for how fast
anything is. bench_wan.py and bench_compose.py need Docker and run with the compose tests."""

from __future__ import annotations

import importlib.util
import json
import re
import subprocess
import sys
from pathlib import Path

import pytest

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")

ROOT = Path(__file__).resolve().parents[2]
NUMBER = r"[\d,]+(?:\.\d+)?"


def run(script: str, *args: str, timeout: float = 240) -> str:
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick", *args], cwd=ROOT,
                          capture_output=True, text=True, timeout=timeout)
    assert done.returncode == 0, f"{script} exited {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


def last_json(out: str):
    return json.loads(out.strip().splitlines()[-1])


def test_bench_wire_quick():
    """The publisher's records are accepted by a default trainer: nothing lost, nothing refused."""
    out = run("bench_wire.py")
    assert re.search(r"experience record: 118 B for 104 B", out), out
    assert re.search(rf"raw zenoh {NUMBER} msg/s, DUCF {NUMBER} msg/s", out), out
    assert re.search(rf"store ingestion .*: {NUMBER} exp/s", out), out
    result = last_json(out)
    assert result["throughput"]["ducf"]["lost"] == [0] and result["throughput"]["ducf"]["refused"] == [{}]
    assert result["throughput"]["ducf"]["median_msgs_per_s"] > 0 and result["ingestion_exp_per_s"] > 0


def test_bench_fleet_quick():
    out = run("bench_fleet.py")
    (row,) = last_json(out)
    assert row["vehicles"] == 250 and row["uploaded"] > 0 and row["stored"] > 0  # the trainer process stored what it got
    assert isinstance(row["sustained"], bool) and row["max_behind_s"] >= 0  # whether it kept up is a figure, not a check
    assert re.search(r"largest sustained fleet: \d+ vehicles at 10 Hz", out), out


def test_bench_aggregator_quick():
    out = run("bench_aggregator.py")
    for n in (4, 16):  # a row per N in both tables: the aggregator process and aggregate_fit in process
        assert len(re.findall(rf"^\| {n} \| {NUMBER} \|", out, re.M)) == 2, out


def test_bench_scale_quick():
    out = run("bench_scale.py", timeout=400)
    assert re.search(rf"^\| 1 \| 1/1 \| {NUMBER} \|", out, re.M), out  # one intersection, its one round done
    assert re.search(r"goal met: every vehicle process ≤ 150 MB", out), out


@pytest.mark.skipif(importlib.util.find_spec("uvicorn") is None or importlib.util.find_spec("websockets") is None,
                    reason="bench_dashboard.py needs the dashboard extra: pip install -e '.[dashboard]'")
def test_bench_dashboard_quick():
    out = run("bench_dashboard.py", timeout=400)
    assert re.search(rf"^repeat 0 dashboard=on : 3 rounds, {NUMBER} rounds/min.*snapshots decoded \d+", out, re.M), out
    for side in ("off", "on"):
        assert re.search(rf"^\| dashboard {side} \| 1 \| {NUMBER} \|", out, re.M), out
    assert re.search(r"^with the dashboard and a page attached: [+-]\d+\.\d%", out, re.M), out


def test_bench_step_quick():
    """DUCF's step rate, beside SUMO's where SUMO is installed (the bench extra)."""
    sumo = importlib.util.find_spec("libsumo") is not None
    out = run("bench_step.py", *(() if sumo else ("--ducf-only",)))
    row = re.search(rf"^\s+2100\s+1\s+({NUMBER})\s+(\S+)", out, re.M)
    assert row, out
    assert float(row[1].replace(",", "")) > 0
    assert (row[2] != "—") == sumo, out


@pytest.mark.skipif(importlib.util.find_spec("onnxruntime") is None or importlib.util.find_spec("onnx") is None,
                    reason="bench_onnx.py needs the onnx extra: pip install -e '.[onnx]'")
def test_bench_onnx_quick():
    out = run("bench_onnx.py")
    assert re.search(r"max \|Δ action\| over 10000 states", out), out
    assert re.search(rf"^\| onnxruntime \| {NUMBER} \| {NUMBER} \|", out, re.M), out
