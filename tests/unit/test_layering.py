"""The import contracts of pyproject.toml ([tool.importlinter]) hold: tiers independent, ``common/`` below
every tier, the daemons free of experiments and benchmarks, no torch in the vehicle interactor or the
aggregator, no daemon module imported by deploy or experiments. Run here so that the README's one test
command checks the layering too (docs/ARCHITECTURE.md, "Layers")."""

import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]


def lint_imports() -> str:
    """import-linter's command, from PATH or beside this Python (a venv's bin/ need not be on PATH)."""
    found = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not Path(found).exists():
        pytest.fail("lint-imports is not installed: pip install -e '.[test]' (the test extra has import-linter)")
    return found


def test_import_contracts_are_kept():
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    env = dict(os.environ, PYTHONPATH=str(ROOT))  # the packages as this checkout has them, installed or not
    done = subprocess.run([lint_imports(), "--no-cache"], cwd=ROOT, capture_output=True, text=True, timeout=120, env=env)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"Contracts: {len(contracts)} kept, 0 broken." in done.stdout, done.stdout
