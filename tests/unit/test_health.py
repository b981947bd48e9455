"""Health files and `ducf health`: fresh and ready is healthy, anything else says why and exits 1."""

from __future__ import annotations

import json
import os
import time

import pytest
from typer.testing import CliRunner

from common.health import HealthWriter, clear_health_file, readiness_problem
from deploy.cli import app


@pytest.mark.parametrize("stats,ready", [
    ({"role": "trainer", "in_run": True}, True),
    ({"role": "trainer", "in_run": False, "run_id": "0123456789abcdef"}, False),  # a persisted run id is not enough
    ({"role": "vehicle", "model_source": "edge"}, True),
    ({"role": "vehicle", "model_source": "file"}, True),
    ({"role": "vehicle", "model_source": None}, False),
    ({"role": "aggregator", "run_id": "0123456789abcdef"}, True),
    ({"role": "aggregator"}, False),
    ({"role": "router"}, False),
    (["not", "a", "dict"], False),
])
def test_readiness_per_role(stats, ready):
    assert (readiness_problem(stats, age_s=1.0) is None) is ready


def test_a_stale_file_is_unhealthy_whatever_it_says():
    assert "stuck" in readiness_problem({"role": "trainer", "in_run": True}, age_s=100.0, max_age_s=15.0)


def test_writer_rewrites_the_file_and_removes_it_when_closed(tmp_path):
    path = tmp_path / "h.json"
    counter = iter(range(1000))
    w = HealthWriter(path, lambda: {"role": "vehicle", "n": next(counter)}, every_s=0.05)
    try:
        deadline = time.monotonic() + 5
        while (not path.exists() or json.loads(path.read_text())["n"] < 2) and time.monotonic() < deadline:
            time.sleep(0.02)
        data = json.loads(path.read_text())
        assert data["n"] >= 2 and data["pid"] == os.getpid() and data["started_at"] <= time.time()
    finally:
        w.close()
    assert not path.exists()


def test_clear_removes_what_a_dead_process_left(tmp_path, monkeypatch):
    path = tmp_path / "h.json"
    path.write_text('{"role": "trainer", "in_run": true}')
    monkeypatch.setenv("DUCF_HEALTH_FILE", str(path))
    clear_health_file()
    assert not path.exists()
    clear_health_file()  # nothing there: no error


def run_health(*args: str, env: dict | None = None):
    return CliRunner().invoke(app, ["health", *args], env=env)


def test_cli_exit_codes(tmp_path):
    path = tmp_path / "h.json"
    r = run_health("--file", str(path))
    assert r.exit_code == 1 and "cannot read" in r.output
    path.write_text(json.dumps({"role": "trainer", "intersection": "A", "in_run": False}))
    r = run_health("--file", str(path))
    assert r.exit_code == 1 and "not taking part" in r.output
    path.write_text(json.dumps({"role": "trainer", "intersection": "A", "in_run": True}))
    r = run_health("--file", str(path))
    assert r.exit_code == 0 and "healthy: trainer A" in r.output
    old = time.time() - 60
    os.utime(path, (old, old))
    r = run_health("--file", str(path), "--max-age", "30")
    assert r.exit_code == 1 and "old" in r.output
    r = run_health(env={"DUCF_HEALTH_FILE": ""})
    assert r.exit_code == 2
