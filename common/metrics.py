"""Prometheus metrics of a daemon: `/metrics` over HTTP when `--metrics-port` is given (off by default).

One module holds every metric so the daemons stay thin wiring: the codec reports every payload it is
asked to decode and every refusal (:class:`common.codec.RejectCounter` calls :func:`received` and
:func:`refused`), the aggregator reports each round's duration (:func:`observe_round`), the trainer each
experience record it receives (:func:`received`), and everything else — model versions, store rows and
bytes, experiences generated and uploaded — is read from the daemon's own ``stats()`` at scrape time,
so a value on `/metrics` is the one `ducf status` shows. Names follow Prometheus' conventions: a
``ducf_`` prefix, base units (seconds, bytes), ``_total`` on counters.

Until :func:`start` runs, the reporting functions are one ``is None`` test each, and prometheus_client
is not even imported: a daemon without ``--metrics-port`` pays nothing.
"""

from __future__ import annotations

import logging
import threading
from collections.abc import Callable

log = logging.getLogger("ducf.metrics")

#: buckets of ``ducf_round_duration_seconds``: a round takes 2 to 40 s in `ducf up`, up to its deadline elsewhere
ROUND_BUCKETS = (0.5, 1, 2, 5, 10, 20, 30, 60, 120, 300, 600)

# stats() key → (metric name, help, type) per role; a key a daemon does not report is left out
_COMMON = {
    "model_version": ("ducf_model_version", "version of the model the daemon holds or drives (edge model; aggregator: global)", "gauge"),
    "global_version": ("ducf_global_model_version", "version of the global model the daemon drives or starts from", "gauge"),
}
_BY_ROLE = {
    "vehicle": {
        "generated": ("ducf_experiences_generated_total", "experiences the vehicles produced", "counter"),
        "uploaded": ("ducf_experiences_uploaded_total", "experiences sent to the trainer (above the threshold)", "counter"),
        "discarded": ("ducf_experiences_discarded_total", "experiences not sent (the communication saving)", "counter"),
        "bytes_sent": ("ducf_experience_bytes_sent_total", "bytes of experience sent", "counter"),
        "sim_clock": ("ducf_sim_time_seconds", "simulated seconds the world has run", "gauge"),
        "snapshots_sent": ("ducf_snapshots_sent_total", "vehicle snapshots published for a viewer", "counter"),
    },
    "trainer": {
        "received": ("ducf_experiences_received_total", "experience records received", "counter"),
        "bytes_received": ("ducf_experience_bytes_received_total", "bytes of experience received", "counter"),
        "store_rows": ("ducf_store_rows", "rows in the experience store", "gauge"),
        "store_bytes": ("ducf_store_bytes", "bytes of the experience store's files on disk", "gauge"),
        "train_steps": ("ducf_train_steps_total", "gradient steps taken", "counter"),
        "last_round": ("ducf_last_round", "the last federated round the trainer took part in (-1: none)", "gauge"),
    },
    "aggregator": {
        "version": ("ducf_model_version", "version of the global model (rounds aggregated in this run)", "gauge"),
        "next_round": ("ducf_next_round", "the round the aggregator runs next", "gauge"),
    },
}

_active: DaemonMetrics | None = None
_lock = threading.Lock()


class _StatsCollector:
    """A prometheus_client collector over the daemon's ``stats()`` (called at each scrape)."""

    def __init__(self, role: str, stats: Callable[[], dict]) -> None:
        self.role, self.stats = role, stats
        self.table = {**_COMMON, **_BY_ROLE.get(role, {})}

    def describe(self):
        return []  # values exist only at collect time; describing none keeps registration from calling stats()

    def collect(self):
        from prometheus_client.core import CounterMetricFamily, GaugeMetricFamily

        try:
            stats = self.stats()
        except Exception as exc:  # a scrape must not take a daemon down; the next one tries again
            log.debug("stats for /metrics failed: %s", exc)
            return
        seen = set()
        for key, (name, doc, kind) in self.table.items():
            value = stats.get(key)
            if name in seen or isinstance(value, bool) or not isinstance(value, (int, float)):
                continue
            seen.add(name)
            if kind == "counter":
                yield CounterMetricFamily(name.removesuffix("_total"), doc, value=value)
            else:
                yield GaugeMetricFamily(name, doc, value=value)


class DaemonMetrics:
    """The metrics of one daemon process in their own registry (so tests can hold several)."""

    def __init__(self, role: str, stats: Callable[[], dict]) -> None:
        from prometheus_client import CollectorRegistry, Counter, Histogram, PlatformCollector, ProcessCollector

        self.role = role
        self.registry = CollectorRegistry()
        ProcessCollector(registry=self.registry)
        PlatformCollector(registry=self.registry)
        self.received = Counter("ducf_messages_received", "messages received, by kind (refused ones included)", ["kind"],
                                registry=self.registry)
        self.refusals = Counter("ducf_refusals", "messages refused, by kind and reason (common/codec.py, RejectCounter)",
                                ["kind", "reason"], registry=self.registry)
        self.round_duration = None
        if role == "aggregator":
            self.round_duration = Histogram("ducf_round_duration_seconds", "from a round's start to its aggregation",
                                            buckets=ROUND_BUCKETS, registry=self.registry)
        self._experience = self.received.labels("experience")  # the hot path: bound once
        self.registry.register(_StatsCollector(role, stats))
        self.server = None

    def text(self) -> str:
        """The exposition text, as `/metrics` serves it."""
        from prometheus_client import generate_latest

        return generate_latest(self.registry).decode()


def start(port: int, host: str, stats: Callable[[], dict]) -> DaemonMetrics:
    """Serve `/metrics` of this process on ``host:port`` (a daemon thread) and make it the process's metrics;
    the role comes from ``stats()["role"]``. OSError when the port is taken."""
    from prometheus_client import start_http_server

    global _active
    metrics = DaemonMetrics(str(stats().get("role", "unknown")), stats)
    server = start_http_server(port, addr=host, registry=metrics.registry)
    metrics.server = server[0] if isinstance(server, tuple) else server
    with _lock:
        _active = metrics
    log.info("metrics on http://%s:%d/metrics", host, port)
    return metrics


def stop() -> None:
    """Stop serving `/metrics`; reporting becomes a no-op again."""
    global _active
    with _lock:
        metrics, _active = _active, None
    if metrics is not None and metrics.server is not None:
        metrics.server.shutdown()
        metrics.server.server_close()


def activate(metrics: DaemonMetrics | None) -> None:
    """Make ``metrics`` the process's metrics without serving them (tests read them with `text`)."""
    global _active
    with _lock:
        _active = metrics


def received(kind: str, n: int = 1) -> None:
    """Count ``n`` received messages of ``kind`` (a fixed kind name, never text a peer chose)."""
    metrics = _active
    if metrics is not None:
        (metrics._experience if kind == "experience" else metrics.received.labels(kind)).inc(n)


def refused(kind: str, reason: str) -> None:
    """Count one refusal (``reason`` is one of the fixed codes of the codec, validation or a daemon)."""
    metrics = _active
    if metrics is not None:
        metrics.refusals.labels(kind, reason).inc()


def observe_round(seconds: float) -> None:
    """The aggregator closed a round after ``seconds``."""
    metrics = _active
    if metrics is not None and metrics.round_duration is not None:
        metrics.round_duration.observe(seconds)
