"""Test-wide settings: hypothesis without per-example deadlines (CI machines are shared and noisy), and
the world's compiled kernels built before any test starts daemons."""

from hypothesis import settings

settings.register_profile("ducf", deadline=None, print_blob=True)
settings.load_profile("ducf")


def pytest_sessionstart(session):
    """Compile vehicle_interactor/kernels.py once (numba caches it on disk, ~5 s the first time), so
    that vehicle interactors started by the integration tests load it instead of all compiling at once."""
    from common.config import load_config
    from vehicle_interactor.world import World

    World(load_config(), [2100.0]).run(3.0)
