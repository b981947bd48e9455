"""common/metrics.py: what `/metrics` exposes, and that the codec's refusals reach it."""

from __future__ import annotations

import urllib.request

import pytest
from prometheus_client.parser import text_string_to_metric_families

from common import metrics
from common.codec import RejectCounter
from common.messages import Clock
from common.zenoh_session import free_tcp_port


def samples(text: str) -> dict[tuple[str, tuple], float]:
    return {(s.name, tuple(sorted(s.labels.items()))): s.value
            for family in text_string_to_metric_families(text) for s in family.samples}


@pytest.fixture
def trainer_metrics():
    stats = {"role": "trainer", "model_version": 7, "global_version": 3, "store_rows": 1200, "store_bytes": 4096, "received": 1500,
             "bytes_received": 177000, "train_steps": 90, "last_round": 2, "per_vehicle": {"ignored": 1}}
    m = metrics.DaemonMetrics("trainer", lambda: stats)
    metrics.activate(m)
    yield m, stats
    metrics.activate(None)


def test_refusals_and_receptions_counted_by_the_codec_are_exposed_by_kind_and_reason(trainer_metrics):
    m, _ = trainer_metrics
    rejects = RejectCounter()
    assert rejects.decode(b"\xc1junk", Clock, "clock") is None
    rejects.refuse("experience", "oversize")
    metrics.received("experience", 3)
    got = samples(m.text())
    assert got["ducf_refusals_total", (("kind", "clock"), ("reason", "not_msgpack"))] == 1
    assert got["ducf_refusals_total", (("kind", "experience"), ("reason", "oversize"))] == 1
    assert got["ducf_messages_received_total", (("kind", "clock"),)] == 1
    assert got["ducf_messages_received_total", (("kind", "experience"),)] == 3


def test_store_rows_bytes_and_versions_come_from_the_daemons_stats_at_scrape_time(trainer_metrics):
    m, stats = trainer_metrics
    got = samples(m.text())
    assert got["ducf_store_rows", ()] == 1200 and got["ducf_store_bytes", ()] == 4096
    assert got["ducf_model_version", ()] == 7 and got["ducf_global_model_version", ()] == 3
    assert got["ducf_experiences_received_total", ()] == 1500
    stats["store_rows"] = 1300
    assert samples(m.text())["ducf_store_rows", ()] == 1300
    assert "ducf_round_duration_seconds_bucket" not in {name for name, _ in got}  # the aggregator's only


def test_the_aggregator_has_a_round_duration_histogram_and_reporting_is_a_no_op_when_off():
    m = metrics.DaemonMetrics("aggregator", lambda: {"role": "aggregator", "version": 4, "next_round": 4})
    metrics.observe_round(1.0)  # not active yet: nothing happens
    metrics.activate(m)
    try:
        metrics.observe_round(1.5)
        metrics.observe_round(12.0)
    finally:
        metrics.activate(None)
    got = samples(m.text())
    assert got["ducf_round_duration_seconds_count", ()] == 2 and got["ducf_round_duration_seconds_sum", ()] == 13.5
    assert got["ducf_round_duration_seconds_bucket", (("le", "2.0"),)] == 1
    assert got["ducf_model_version", ()] == 4 and got["ducf_next_round", ()] == 4


def test_start_serves_the_exposition_over_http_on_loopback():
    port = free_tcp_port()
    metrics.start(port, "127.0.0.1", lambda: {"role": "vehicle", "generated": 10, "uploaded": 4, "model_version": 1})
    try:
        with urllib.request.urlopen(f"http://127.0.0.1:{port}/metrics", timeout=5) as reply:
            got = samples(reply.read().decode())
    finally:
        metrics.stop()
    assert got["ducf_experiences_generated_total", ()] == 10 and got["ducf_experiences_uploaded_total", ()] == 4
    assert any(name.startswith("process_") for name, _ in got)
