"""Test-wide settings: hypothesis without per-example deadlines (CI machines are shared and noisy), and
the world's compiled kernels built before any test starts daemons."""

import pytest
from hypothesis import settings

settings.register_profile("ducf", deadline=None, print_blob=True)
settings.load_profile("ducf")


def pytest_sessionstart(session):
    """Compile vehicle_interactor/kernels.py once (numba caches it on disk, ~5 s the first time), so
    that vehicle interactors started by the integration tests load it instead of all compiling at once."""
    from common.config import load_config
    from vehicle_interactor.world import World

    World(load_config(), [2100.0]).run(3.0)


@pytest.hookimpl(hookwrapper=True)
def pytest_runtest_makereport(item, call):
    """Keep each phase's report on the test item (``item.rep_call``), so a fixture can see in its teardown
    whether the test failed (the compose tests then attach every service's logs)."""
    outcome = yield
    report = outcome.get_result()
    setattr(item, f"rep_{report.when}", report)
