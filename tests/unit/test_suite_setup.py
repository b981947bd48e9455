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


def test_not_slow_deselects_the_long_runs():
    """The two runs that take minutes each (the whole experiment suite in quick mode and the default
    training run) are left out by ``-m "not slow"``."""
    done = subprocess.run([sys.executable, "-m", "pytest", "--collect-only", "-q", "-p", "no:cacheprovider", "-m", "slow",
                           "tests/integration"], cwd=ROOT, capture_output=True, text=True, timeout=120)
    selected = {line.split("::")[0] for line in done.stdout.splitlines() if "::" in line}
    assert {"tests/integration/test_experiment_quick.py", "tests/integration/test_full_training.py"} <= selected, done.stdout
