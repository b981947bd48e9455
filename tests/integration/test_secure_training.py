"""The tiers train over mutual TLS with client certificates, under the role ACL, on 127.0.0.1."""

from __future__ import annotations

import pytest
import zenoh

from common.zenoh_session import free_tcp_port
from deploy.launcher import Processes
from deploy.secure_profile import to_zenoh_config, trainer_cn, vehicle_cn, write_secure_router_config
from tests.integration.harness import FAST, log_events, make_certs, tls_sets

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")


def test_tiers_train_over_mtls(tmp_path):
    certs = make_certs(tmp_path / "certs", "A", "B")
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    conf = write_secure_router_config(certs, endpoint, ["A", "B"])
    sets = [*FAST, "federation.rounds=2", "federation.expected_trainers=2", f"store.path={tmp_path / 'store'}", f"federation.checkpoint_dir={tmp_path / 'ckpt'}"]

    with zenoh.open(to_zenoh_config(conf)):
        procs = Processes(tmp_path, endpoint, sets, None)
        try:
            procs.start("aggregator", "aggregator", *tls_sets(certs, "aggregator"))
            for x, density in (("A", "600"), ("B", "1800")):
                procs.start(f"trainer-{x}", "trainer", "--intersection", x, "--density", density, *tls_sets(certs, trainer_cn(x)))
                procs.start(f"vehicle-{x}", "vehicle", "--intersection", x, "--density", density, *tls_sets(certs, vehicle_cn(x)))
            assert procs.tiers["aggregator"].process.wait(timeout=240) == 0
        finally:
            codes = procs.stop_all()
    assert all(code == 0 for code in codes.values()), codes
    rounds = log_events(tmp_path / "logs" / "aggregator.log", "round_aggregated")
    assert [int(r["round"]) for r in rounds] == [0, 1] and all(r["updates"] == "2" for r in rounds)
    for x in ("A", "B"):
        stats = procs.read_stats(f"trainer-{x}")
        assert stats["received"] > 0 and stats["received"] == procs.read_stats(f"vehicle-{x}")["uploaded"]
