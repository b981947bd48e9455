"""Test-wide settings: hypothesis without per-example deadlines (CI machines are shared and noisy), and
the world's compiled kernels built once for the tests that start processes on the compiled engine."""

import pytest
from hypothesis import settings

settings.register_profile("ducf", deadline=None, print_blob=True)
settings.load_profile("ducf")


@pytest.fixture(scope="session")
def compiled_kernels():
    """Compile vehicle_interactor/kernels.py once (numba caches it on disk, ~5 s the first time), so that
    the vehicle interactors a test starts with ``vehicle.engine=compiled`` load the cache instead of all
    compiling it at once. A session fixture rather than a session hook: only the tests that start such
    processes ask for it (``pytest.mark.usefixtures("compiled_kernels")``), so a run of unit tests that
    never builds a compiled World does not pay for numba; one that does compiles in its own process."""
    from common.config import load_config
    from vehicle_interactor.world import World

    World(load_config(), [2100.0], engine="compiled").run(3.0)


def pytest_collection_modifyitems(config, items):
    """A Docker test is a slow test too: `-m "not slow"` is the quick suite (unit tests, the in-memory
    federation and the process tests on loopback), and the compose, WAN and Swarm runs (15–25 minutes)
    come with the full suite, as in CI."""
    for item in items:
        if item.get_closest_marker("docker") is not None and item.get_closest_marker("slow") is None:
            item.add_marker(pytest.mark.slow)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Keep each phase's report on the test item (``item.rep_call``), so a fixture can see in its teardown
    whether the test failed (the compose tests then attach every service's logs)."""
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"rep_{report.when}", report)
