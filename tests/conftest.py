"""Test-wide settings: hypothesis without per-example deadlines (CI machines are shared and noisy)."""

from hypothesis import settings

settings.register_profile("ducf", deadline=None, print_blob=True)
settings.load_profile("ducf")
