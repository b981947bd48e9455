"""Daemon command lines: JSON logs, masked secrets, one-line errors with exit code 2, dry runs."""

import json
import os
import subprocess
import sys

import pytest


def ducf(*args: str, **env: str) -> subprocess.CompletedProcess:
    return subprocess.run([sys.executable, "-m", "deploy.cli", *args], capture_output=True, text=True, timeout=120,
                          env=dict(os.environ, DUCF_CONNECT="tcp/127.0.0.1:1", **env))


def test_log_json_lines_parse_and_the_start_line_masks_the_key():
    r = ducf("vehicle", "--intersection", "A", "--density", "300", "--log-json",
             "--set", "zenoh.tls_root_ca=/c/ca.pem", "--set", "zenoh.tls_cert=/c/v.pem", "--set", "zenoh.tls_key=/c/v.key",
             DUCF_DRY_RUN="1")
    assert r.returncode == 0, r.stderr
    lines = [json.loads(line) for line in r.stderr.strip().splitlines()]
    start = next(line for line in lines if line["event"] == "starting")
    assert start["config"]["zenoh"]["tls_key"] == "***" and start["config"]["zenoh"]["tls_cert"] == "/c/v.pem"
    assert start["config"]["zenoh"]["connect"] == ["tcp/127.0.0.1:1"]  # from $DUCF_CONNECT
    assert "/c/v.key" not in r.stderr


@pytest.mark.parametrize(
    "args,message",
    [
        (["trainer", "--intersection", "A", "--density", "0"], "--density"),
        (["vehicle", "--intersection", "A/B", "--density", "300"], "intersection id"),
        (["aggregator", "--set", "federation.strategy=mode"], "federation.strategy"),
        (["aggregator", "--set", "nonsense"], "section.key=value"),
        (["aggregator", "--config", "/nonexistent.toml"], "not found"),
    ],
)
def test_bad_values_exit_2_with_one_line(args, message):
    r = ducf(*args)
    assert r.returncode == 2, r.stderr
    assert message in r.stderr and "Traceback" not in r.stderr
    assert len([line for line in r.stderr.splitlines() if line.startswith("error:")]) == 1


def test_no_router_within_the_timeout_exits_3():
    r = ducf("aggregator", "--connect-timeout", "1")
    assert r.returncode == 3 and "no_router" in r.stderr
