"""Every daemon serves Prometheus `/metrics` with --metrics-port: scraped while they train, parsed with
prometheus_client's own parser."""

from __future__ import annotations

import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families

from common.zenoh_session import free_tcp_port
from deploy.launcher import Processes
from tests.integration.harness import FAST, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")


def scrape(port: int) -> dict[str, float] | None:
    """name{labels} → value, or None while nothing answers."""
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=2) as reply:
            text = reply.read().decode()
    except OSError:
        return None
    out = {}
    for family in text_string_to_metric_families(text):
        for s in family.samples:
            out[s.name + "".join(f"{{{k}={v}}}" for k, v in sorted(s.labels.items()))] = s.value
    return out


def test_the_three_daemons_serve_metrics_while_they_train(tmp_path):
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    ports = {name: free_tcp_port() for name in ("aggregator", "trainer-A", "vehicle-A")}
    procs = Processes(tmp_path, endpoint, [*FAST, "federation.rounds=3", "federation.linger=true", f"store.path={tmp_path / 'store'}",
                                           f"federation.checkpoint_dir={tmp_path / 'ckpt'}"], None)
    try:
        procs.start("router", "router", "--listen", endpoint, daemon=False)
        procs.start("aggregator", "aggregator", "--metrics-port", str(ports["aggregator"]))
        procs.start("trainer-A", "trainer", "--intersection", "A", "--density", "1200", "--metrics-port", str(ports["trainer-A"]))
        procs.start("vehicle-A", "vehicle", "--intersection", "A", "--density", "1200", "--metrics-port", str(ports["vehicle-A"]))

        def rounds_done() -> bool:  # the aggregator lingers after its last round: its /metrics stays up
            got = scrape(ports["aggregator"])
            return bool(got) and got.get("ducf_round_duration_seconds_count", 0) >= 2

        wait_for(rounds_done, 240, "two rounds in ducf_round_duration_seconds", poll_s=1.0)
        aggregator, trainer, vehicle = (scrape(ports[n]) for n in ("aggregator", "trainer-A", "vehicle-A"))
    finally:
        procs.stop_all()
    assert aggregator["ducf_model_version"] >= 2
    assert aggregator["ducf_messages_received_total{kind=local_update}"] >= 2
    assert trainer["ducf_store_rows"] > 0 and trainer["ducf_store_bytes"] > 0
    assert trainer["ducf_messages_received_total{kind=experience}"] >= trainer["ducf_store_rows"]
    assert trainer["ducf_messages_received_total{kind=round_start}"] >= 2
    assert vehicle["ducf_experiences_generated_total"] >= vehicle["ducf_experiences_uploaded_total"] > 0
    assert vehicle["ducf_messages_received_total{kind=threshold}"] > 0
    assert vehicle["ducf_model_version"] > 0
    assert vehicle["ducf_snapshots_sent_total"] == 0  # nobody subscribed to its snapshots
    for got in (aggregator, trainer, vehicle):
        assert "process_resident_memory_bytes" in got
