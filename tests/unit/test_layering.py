"""The import contracts of pyproject.toml ([tool.importlinter]) hold: tiers independent, ``common/`` below
every tier, the daemons free of experiments and benchmarks, no torch in the vehicle interactor or the
aggregator, no daemon module imported by deploy or experiments, and deploy, experiments and benchmarks
using a tier only through its package's exports. Run here so that the README's one test command checks
the layering too (docs/ARCHITECTURE.md, "Layers" and "Who may import what")."""

import ast
import os
import shutil
import subprocess
import sys
import tomllib
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parents[2]
TIERS = ("vehicle_interactor", "edge_trainer", "cloud_aggregator")
CONSUMERS = ("deploy", "experiments", "benchmarks")


def lint_imports() -> str:
    """import-linter's command, from PATH or beside this Python (a venv's bin/ need not be on PATH)."""
    found = shutil.which("lint-imports") or str(Path(sys.executable).with_name("lint-imports"))
    if not Path(found).exists():
        pytest.fail("lint-imports is not installed: pip install -e '.[test]' (the test extra has import-linter)")
    return found


def run_lint_imports(root: Path) -> subprocess.CompletedProcess:
    env = dict(os.environ, PYTHONPATH=str(root))  # the packages as `root` has them, installed or not
    return subprocess.run([lint_imports(), "--no-cache"], cwd=root, capture_output=True, text=True, timeout=120, env=env)


def test_import_contracts_are_kept():
    contracts = tomllib.loads((ROOT / "pyproject.toml").read_text())["tool"]["importlinter"]["contracts"]
    done = run_lint_imports(ROOT)
    assert done.returncode == 0, done.stdout + done.stderr
    assert f"Contracts: {len(contracts)} kept, 0 broken." in done.stdout, done.stdout


def test_importing_a_tier_module_from_deploy_experiments_or_benchmarks_breaks_a_contract(tmp_path):
    """The wildcards of the public-surface contract match real modules: a copy of the tree with one
    submodule import per consumer fails lint-imports, naming each."""
    for package in (*TIERS, *CONSUMERS, "common"):
        shutil.copytree(ROOT / package, tmp_path / package, ignore=shutil.ignore_patterns("__pycache__"))
    shutil.copy(ROOT / "pyproject.toml", tmp_path)
    offending = {"deploy": "vehicle_interactor.world", "experiments": "edge_trainer.policy_net",
                 "benchmarks": "cloud_aggregator.checkpoint"}
    for consumer, module in offending.items():
        (tmp_path / consumer / "reaches_in.py").write_text(f"import {module}\n")
    done = run_lint_imports(tmp_path)
    assert done.returncode != 0, done.stdout
    for consumer, module in offending.items():
        assert f"{consumer}.reaches_in -> {module}" in done.stdout, done.stdout


def exported(tier: str) -> set[str]:
    """The names in a tier package's ``__all__``, read without importing it (edge_trainer's imports torch)."""
    tree = ast.parse((ROOT / tier / "__init__.py").read_text())
    for node in tree.body:
        if isinstance(node, ast.Assign) and any(isinstance(t, ast.Name) and t.id == "__all__" for t in node.targets):
            return set(ast.literal_eval(node.value))
    raise AssertionError(f"{tier}/__init__.py has no __all__")


def names_taken_from_tiers(package: str) -> list[tuple[str, str, str]]:
    """(file, tier, name) for every ``from TIER import name`` under `package`."""
    out = []
    for path in sorted((ROOT / package).rglob("*.py")):
        for node in ast.walk(ast.parse(path.read_text())):
            if isinstance(node, ast.ImportFrom) and node.level == 0 and node.module in TIERS:
                out += [(str(path.relative_to(ROOT)), node.module, alias.name) for alias in node.names]
    return out


def test_what_deploy_experiments_and_benchmarks_take_from_a_tier_is_in_its_all():
    """import-linter sees which module is imported, not which name: __all__ is the list of public names."""
    public = {tier: exported(tier) for tier in TIERS}
    taken = [item for package in CONSUMERS for item in names_taken_from_tiers(package)]
    assert taken, "no consumer imports a tier package: the scan finds nothing"
    assert [item for item in taken if item[2] not in public[item[1]]] == []


def test_deploy_builds_no_world():
    """deploy evaluates a model through `vehicle_interactor.evaluate`; the world and its steps stay with
    the interactor and the experiments."""
    assert [item for item in names_taken_from_tiers("deploy") if item[2] in ("World", "StepExperience")] == []
