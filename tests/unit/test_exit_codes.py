"""Exit codes come from the exceptions that cause them (common.runtime.exit_code_of), and every code a
daemon can end with is in the one table, EXIT_CODES."""

import pytest

from cloud_aggregator.daemon import QuorumError
from common import runtime
from common.config import ConfigError
from common.runtime import EXIT_CODES, GaveUp, exit_code_of


@pytest.mark.parametrize(("exc", "code"), [
    (QuorumError("round 3 missed its quorum"), runtime.EXIT_QUORUM),
    (ConfigError("learning.lr must be > 0"), runtime.EXIT_USAGE),
    (ValueError("bad id"), runtime.EXIT_USAGE),
    (RuntimeError("a bug"), runtime.EXIT_ERROR),
    (GaveUp("gave up"), runtime.EXIT_ERROR),
    (KeyError("x"), runtime.EXIT_ERROR),
])
def test_exit_code_of(exc, code):
    assert exit_code_of(exc) == code


def test_every_code_is_in_the_table():
    constants = {value for name, value in vars(runtime).items() if name.startswith("EXIT_") and isinstance(value, int)}
    assert constants == set(EXIT_CODES)

    def subclasses(cls):
        for sub in cls.__subclasses__():
            yield sub
            yield from subclasses(sub)

    assert QuorumError in set(subclasses(GaveUp))
    assert all(sub.exit_code in EXIT_CODES for sub in subclasses(GaveUp))
