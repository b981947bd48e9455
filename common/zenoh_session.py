"""Zenoh sessions built from :class:`common.config.ZenohParams`, with docs/ARCHITECTURE.md, "Zenoh", applied once.

Every session gets: explicit endpoints (no multicast scouting, so nothing leaves loopback unless a
config says so), shared memory off unless asked for (it leaked segment files and wore out a Python
router), TLS keys when the config has them, and a client that waits and retries until its router is
up, so daemons can be started in any order.
"""

from __future__ import annotations

import json
import logging
import signal
import socket
import threading
import time
from collections.abc import Iterator, Mapping
from contextlib import contextmanager
from typing import Any

import zenoh

from common.config import ZenohParams
from common.wire_limits import TRANSPORT_MAX_MESSAGE_SIZE

log = logging.getLogger(__name__)


def _set(conf: zenoh.Config, key: str, value: Any) -> None:
    conf.insert_json5(key, json.dumps(value))


def _base(mode: str, connect: list[str], listen: list[str], shared_memory: bool) -> zenoh.Config:
    conf = zenoh.Config()
    _set(conf, "mode", mode)
    _set(conf, "connect/endpoints", connect)
    _set(conf, "listen/endpoints", listen)
    _set(conf, "scouting/multicast/enabled", False)
    _set(conf, "transport/shared_memory/enabled", shared_memory)
    # the first layer of the size limits (common/wire_limits.py): Zenoh's default is 1 GiB
    _set(conf, "transport/link/rx/max_message_size", TRANSPORT_MAX_MESSAGE_SIZE)
    return conf


def make_config(params: ZenohParams, *, connect_timeout_s: float | None = None) -> zenoh.Config:
    """Session config from ``params``; ``connect_timeout_s`` None waits for the router for ever (retrying)."""
    conf = _base(params.mode, list(params.connect), list(params.listen), params.shared_memory)
    if params.connect:
        _set(conf, "connect/timeout_ms", -1 if connect_timeout_s is None else int(connect_timeout_s * 1000))
        _set(conf, "connect/exit_on_failure", False)
        _set(conf, "connect/retry", {"period_init_ms": 200, "period_max_ms": 2000, "period_increase_factor": 2})
    tls = "transport/link/tls"
    if params.tls_root_ca:
        _set(conf, f"{tls}/root_ca_certificate", params.tls_root_ca)
    if bool(params.tls_cert) != bool(params.tls_key):
        raise ValueError("zenoh.tls_cert and zenoh.tls_key must be set together")
    if params.tls_cert:
        # One certificate serves both sides: outgoing links (mTLS client identity) and our listeners.
        _set(conf, f"{tls}/connect_certificate", params.tls_cert)
        _set(conf, f"{tls}/connect_private_key", params.tls_key)
        if params.listen:
            _set(conf, f"{tls}/listen_certificate", params.tls_cert)
            _set(conf, f"{tls}/listen_private_key", params.tls_key)
        # Mutual TLS whenever we hold a CA to check the peer's certificate with.
        _set(conf, f"{tls}/enable_mtls", bool(params.tls_root_ca))
    return conf


@contextmanager
def open_session(params: ZenohParams, *, connect_timeout_s: float | None = None) -> Iterator[zenoh.Session]:
    """An open session for the ``with`` block, closed on the way out (an unclosed one can hang the exit)."""
    log.info("opening zenoh %s session: connect=%s listen=%s", params.mode, list(params.connect), list(params.listen))
    session = zenoh.open(make_config(params, connect_timeout_s=connect_timeout_s))
    try:
        yield session
    finally:
        session.close()
        log.info("zenoh session closed")


def router_config(listen: list[str], extra_json5: Mapping[str, Any] | None = None) -> zenoh.Config:
    """Router-mode config listening on ``listen``; ``extra_json5`` maps config keys to values (e.g. access_control)."""
    conf = _base("router", [], list(listen), shared_memory=False)
    for key, value in (extra_json5 or {}).items():
        _set(conf, key, value)
    return conf


@contextmanager
def embedded_router(listen: list[str], extra_json5: Mapping[str, Any] | None = None) -> Iterator[zenoh.Session]:
    """A Python Zenoh router for the ``with`` block (tests, the local launcher)."""
    router = zenoh.open(router_config(listen, extra_json5))
    log.info("embedded zenoh router listening on %s", list(listen))
    try:
        yield router
    finally:
        router.close()
        log.info("embedded zenoh router stopped")


def run_embedded_router(listen: list[str], extra_json5: Mapping[str, Any] | None = None,
                        stop: threading.Event | None = None) -> None:
    """Run a router until ``stop`` is set, or (when None) until SIGTERM/SIGINT in the main thread."""
    if stop is None:
        stop = threading.Event()
        for sig in (signal.SIGTERM, signal.SIGINT):
            signal.signal(sig, lambda *_: stop.set())
    with embedded_router(listen, extra_json5):
        while not stop.wait(0.5):
            pass


def free_tcp_port() -> int:
    """A TCP port free on 127.0.0.1 right now (the OS picks it)."""
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as sock:
        sock.bind(("127.0.0.1", 0))
        return sock.getsockname()[1]


def declare_publisher(session: zenoh.Session, key: str, *, reliable: bool) -> zenoh.Publisher:
    """A publisher that BLOCKs under congestion when ``reliable`` (weights, round control), else DROPs."""
    cc = zenoh.CongestionControl.BLOCK if reliable else zenoh.CongestionControl.DROP
    return session.declare_publisher(key, congestion_control=cc)


def wait_matching(publisher: zenoh.Publisher, timeout_s: float) -> bool:
    """Whether a subscriber matched ``publisher`` within ``timeout_s`` (a late subscriber sees no history)."""
    deadline = time.monotonic() + timeout_s
    while not publisher.matching_status.matching:
        if time.monotonic() >= deadline:
            return False
        time.sleep(0.01)
    return True


def get_latest(session: zenoh.Session, key: str, *, timeout_s: float = 2.0, retry_s: float = 0.1) -> bytes | None:
    """:func:`common.bus.get_latest` on a bare session (tools and tests that hold no bus)."""
    from common.bus import ZenohBus, get_latest as on_bus

    return on_bus(ZenohBus(session), key, timeout_s=timeout_s, retry_s=retry_s)
