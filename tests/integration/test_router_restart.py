"""Stop the router mid-run and start it again: the tiers reconnect and the run finishes."""

import pytest

from deploy.watcher import TrafficWatcher
from tests.integration.harness import log_events, one_intersection, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")


def test_tiers_reconnect_after_the_router_comes_back(tmp_path):
    from common.config import ZenohParams
    from common.zenoh_session import open_session

    procs, endpoint = one_intersection(tmp_path, "federation.rounds=4", "federation.round_deadline_s=8",
                                       "federation.max_round_retries=10")
    watcher = TrafficWatcher()
    try:
        ca_log = tmp_path / "logs" / "aggregator.log"
        wait_for(lambda: len(log_events(ca_log, "round_aggregated")) >= 1, 120, "round 0")

        assert procs.stop("router") == 0  # the router goes away mid-run …
        for name in ("aggregator", "trainer-A", "vehicle-A"):
            assert procs.tiers[name].process.poll() is None, f"{name} died with its router"
        procs.tiers.pop("router")
        procs.start("router", "router", "--listen", endpoint, daemon=False)  # … and comes back
        with open_session(ZenohParams(connect=(endpoint,))) as s:
            sub = s.declare_subscriber("ducf/**", watcher)
            wait_for(lambda: watcher.messages["VI->ET"] > 0, 60, "vehicle traffic through the new router")
            sub.undeclare()
        wait_for(lambda: procs.tiers["aggregator"].process.poll() is not None, 240, "the run to finish")
        assert procs.tiers["aggregator"].process.returncode == 0
        rounds = [int(e["round"]) for e in log_events(ca_log, "round_aggregated")]
        assert rounds == [0, 1, 2, 3]
    finally:
        codes = procs.stop_all()
    assert all(code == 0 for code in codes.values()), codes
