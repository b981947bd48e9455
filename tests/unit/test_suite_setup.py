"""The test session itself: a run of unit tests that builds no compiled World does not load numba (the
kernels' warm-up is the ``compiled_kernels`` fixture of tests/conftest.py, asked for only by the tests
that start vehicle interactors on the compiled engine), and the long runs carry the ``slow`` marker."""

import subprocess
import sys
from pathlib import Path

ROOT = Path(__file__).resolve().parents[2]

PROBE = """
import sys, pytest
code = pytest.main(["-q", "-p", "no:cacheprovider", "tests/unit/test_keys.py"])
print("numba loaded:", "numba" in sys.modules)
sys.exit(code)
"""


def test_a_unit_test_file_runs_without_compiling_the_kernels():
    done = subprocess.run([sys.executable, "-c", PROBE], cwd=ROOT, capture_output=True, text=True, timeout=120)
    assert done.returncode == 0, done.stdout + done.stderr
    assert "numba loaded: False" in done.stdout, done.stdout


QUICK_PROCESS_TESTS = {  # what the quick suite keeps of the tests that start processes: the tiers over a router
    "tests/integration/test_three_tiers.py", "tests/integration/test_zenoh_wire.py",
    "tests/integration/test_zenohd.py", "tests/integration/test_secure_profile.py",
}


def collected(marker: str) -> set[str]:
    done = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", "-m", marker,
                           "tests/integration"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    return {line.split("::")[0] for line in done.stdout.splitlines() if "::" in line}


def test_not_slow_deselects_the_long_runs_and_keeps_a_few_process_tests():
    """``-m "not slow"`` is the quick suite: the unit, property and in-memory federation tests, and of the
    tests with real processes only the tiers over an embedded router, over the official zenohd and over
    mTLS. The long runs (the experiment suite in quick mode, the default training run), every Docker test
    and the other process tests come with the full suite."""
    slow, quick = collected("slow"), collected("not slow")
    assert {"tests/integration/test_experiment_quick.py", "tests/integration/test_full_training.py",
            "tests/integration/test_compose.py", "tests/integration/test_wan.py", "tests/integration/test_swarm.py"} <= slow, slow
    assert quick == QUICK_PROCESS_TESTS, quick
