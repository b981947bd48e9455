"""The Docker benchmarks run on this tree: bench_compose.py and bench_wan.py in their ``--quick`` modes,
as processes, checked for a zero exit and the figures they print (not for how fast anything is)."""

from __future__ import annotations

import json
import re
import subprocess
import sys

import pytest

from deploy.compose_driver import ROOT

pytestmark = [pytest.mark.docker, pytest.mark.integration]


pytestmark.append(pytest.mark.usefixtures("docker_engine"))


def run(script: str, timeout: float) -> str:
    done = subprocess.run([sys.executable, str(ROOT / "benchmarks" / script), "--quick"], cwd=ROOT, capture_output=True,
                          text=True, timeout=timeout)
    assert done.returncode == 0, f"{script} exited {done.returncode}:\n{done.stdout[-3000:]}\n{done.stderr[-3000:]}"
    return done.stdout


def test_bench_wan_quick():
    out = run("bench_wan.py", 1500)
    rows = [json.loads(line) for line in out.splitlines() if line.startswith("{")]
    assert [r["scenario"] for r in rows] == ["plain", "site D cut off 20 s"], out
    for r in rows:
        assert r["rounds_completed"] >= 3 and r["rounds_unique"], r
        assert sum(r["experience_lost"].values()) == 0, r
        assert all(r["uplink_bytes"][x] > 0 and r["site_bytes"][x] > r["uplink_bytes"][x] for x in "ABCD"), r
    assert rows[1]["cut_off_sim_s"]["D"] > 0, rows[1]
    assert re.search(r"^scenario +rounds +s/round", out, re.M), out


def test_bench_compose_quick():
    out = json.loads(run("bench_compose.py", 1500))
    assert out["rounds"] == 2 and len(out["round_seconds"]) == 2, out
    assert out["up_wait_s"] > 0 and out["up_to_last_round_s"] >= out["up_wait_s"], out
    assert set(out["image_mb"]) == {"ducf-lean:local", "ducf-trainer:local"} and len(out["memory"]) == 14, out
