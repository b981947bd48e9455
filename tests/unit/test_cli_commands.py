"""The `ducf` command loads a subcommand's module only when it runs, and leaves out what the
installation cannot run (the lean image has no torch)."""

from __future__ import annotations

import json
import os
import subprocess
import sys

import pytest
from typer.testing import CliRunner

from deploy import cli

# top-level packages that a tier's daemon must not import: the others' tiers and the heavy extras
FOREIGN = {
    "vehicle": {"edge_trainer", "cloud_aggregator", "experiments", "torch", "matplotlib"},
    "aggregator": {"edge_trainer", "vehicle_interactor", "experiments", "torch", "matplotlib"},
    "trainer": {"vehicle_interactor", "cloud_aggregator", "experiments", "matplotlib"},
}
PROBE = """
import json, sys
from deploy.cli import app
try:
    app(sys.argv[1:])
except SystemExit as exc:
    assert not exc.code, exc.code
import importlib, os
importlib.import_module(os.environ["PROBE_MODULE"])
print(json.dumps(sorted({m.split('.')[0] for m in sys.modules})))
"""
DAEMON_MODULE = {"vehicle": "vehicle_interactor.daemon", "aggregator": "cloud_aggregator.daemon", "trainer": "edge_trainer.daemon"}


@pytest.mark.parametrize("role,args", [
    ("vehicle", ["vehicle", "--intersection", "A", "--density", "300"]),
    ("aggregator", ["aggregator"]),
    ("trainer", ["trainer", "--intersection", "A", "--density", "300"]),
])
def test_a_daemons_start_imports_only_its_tier_and_common(role, args):
    # the daemon module is imported after the dry run (which stops before building the daemon)
    env = dict(os.environ, DUCF_DRY_RUN="1", DUCF_CONNECT="tcp/127.0.0.1:1", PROBE_MODULE=DAEMON_MODULE[role])
    r = subprocess.run([sys.executable, "-c", PROBE, *args], capture_output=True, text=True, timeout=120, env=env)
    assert r.returncode == 0 and "dry_run" in r.stderr, r.stderr[-2000:]
    loaded = set(json.loads(r.stdout.strip().splitlines()[-1]))
    assert {"common", DAEMON_MODULE[role].split(".")[0]} <= loaded
    assert not loaded & FOREIGN[role], f"ducf {role} imported {sorted(loaded & FOREIGN[role])}"


def test_help_lists_every_command_when_everything_is_installed():
    r = CliRunner().invoke(cli.app, ["--help"])
    assert r.exit_code == 0
    for name in cli.COMMANDS:
        assert name in r.output, name


def test_a_command_whose_packages_are_missing_is_hidden_and_refuses_with_one_line(monkeypatch):
    real = cli.importlib.util.find_spec
    monkeypatch.setattr(cli.importlib.util, "find_spec", lambda name, *a: None if name == "torch" else real(name, *a))
    assert cli.COMMANDS["trainer"].missing() == ["torch"] and cli.COMMANDS["vehicle"].missing() == []
    listed = cli.LazyCommands().list_commands(None)
    assert "trainer" not in listed and "up" not in listed and "experiment" not in listed
    assert {"vehicle", "aggregator", "router", "status", "health", "keys", "sim", "eval", "chaos"} <= set(listed)
    r = CliRunner().invoke(cli.app, ["trainer", "--intersection", "A", "--density", "300"])
    assert r.exit_code == 2
    assert "torch" in r.output and "trainer image" in r.output
