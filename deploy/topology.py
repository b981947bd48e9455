"""The router topologies of `ducf up`, and the byte-counting relay that measures the edge↔cloud links.

``single`` (the default): one embedded router; every tier connects to it; its watcher subscribes to
``ducf/edge/**`` and ``ducf/cloud/**`` (everything the tiers send each other, and not ``ducf/view/**``: a
subscriber there would make the vehicle interactors send their snapshots with no viewer watching).

``edge-cloud``: the paper's drawing. A cloud router (the aggregator connects there) and one router per
intersection site (that site's vehicle interactor and edge trainer connect there); each site router
connects to the cloud router, so the routers mesh and Zenoh routes every message only where it is
subscribed. All of them are router sessions opened in the launcher's own process (as the single
router is; `common.zenoh_session.embedded_router`), each listening on a free port of 127.0.0.1. A
site router does not dial the cloud router directly but a :class:`ByteRelay` on 127.0.0.1 that
forwards to it and counts the bytes of that TCP connection each way: what actually crosses each
site↔cloud link, whatever Zenoh puts on it (framing, declarations, keep-alives, liveliness).

Each router has its own watcher subscription, chosen so that watching does not move traffic between
routers (a subscriber on ``ducf/**`` at the cloud router would pull every site's experience across its
link): a site router's watcher takes only that site's keys (``ducf/edge/{x}/**``), the cloud router's
only ``ducf/cloud/**``. The key sets are disjoint, so the one `TrafficWatcher` behind all of them sees
each message once, as in ``single``, and also counts it under the router that delivered it.
"""

from __future__ import annotations

import logging
import socket
import threading
from collections.abc import Iterator
from contextlib import ExitStack, contextmanager
from dataclasses import dataclass, field

from common import keys
from common.runtime import event

log = logging.getLogger("ducf.up")
SINGLE, EDGE_CLOUD = "single", "edge-cloud"
TOPOLOGIES = (SINGLE, EDGE_CLOUD)
LOOPBACK = "127.0.0.1"
CLOUD, SINGLE_ROUTER = "cloud", "router"


def endpoint(port: int) -> str:
    return f"tcp/{LOOPBACK}:{port}"


@dataclass(frozen=True)
class RouterSpec:
    name: str
    port: int
    watch: str  # the key expression(s) its watcher subscribes to, separated by spaces
    site: str | None = None  # a site router's intersection
    relay_port: int | None = None  # a site router connects here (its relay to the cloud router)

    @property
    def endpoint(self) -> str:
        return endpoint(self.port)


@dataclass(frozen=True)
class Plan:
    """Which routers run, where they listen, and which router each tier connects to."""

    topology: str
    routers: tuple[RouterSpec, ...]

    @property
    def cloud(self) -> RouterSpec:
        """The router the aggregator connects to (in ``single``, the only one)."""
        return self.routers[0]

    def endpoint_of(self, x: str | None) -> str:
        """Where a tier of intersection `x` connects (None: the aggregator)."""
        for r in self.routers:
            if r.site is not None and r.site == x:
                return r.endpoint
        return self.cloud.endpoint


def plan(topology: str, intersections: list[str], port: int | None = None) -> Plan:
    """The routers of a run; `port` is the single router's, or the cloud router's (default: a free one);
    every other router and relay gets a free port of 127.0.0.1."""
    from common.zenoh_session import free_tcp_port

    if topology not in TOPOLOGIES:
        raise ValueError(f"topology must be one of {', '.join(TOPOLOGIES)}, got {topology!r}")
    first = port or free_tcp_port()
    if topology == SINGLE:
        return Plan(SINGLE, (RouterSpec(SINGLE_ROUTER, first, f"{keys.PREFIX}/edge/** {keys.PREFIX}/cloud/**"),))
    sites = tuple(RouterSpec(f"site-{x}", free_tcp_port(), f"{keys.PREFIX}/edge/{keys.check_id(x, 'intersection id')}/**",
                             site=x, relay_port=free_tcp_port()) for x in intersections)
    return Plan(EDGE_CLOUD, (RouterSpec(CLOUD, first, f"{keys.PREFIX}/cloud/**"), *sites))


class ByteRelay:
    """A TCP relay from 127.0.0.1:`port` to 127.0.0.1:`target_port` that counts the bytes each way.

    ``up``: bytes the connecting side (a site router) sent towards the target (the cloud router);
    ``down``: bytes back. Bounded: at most ``max_connections`` at once (a router opens one link and
    another only after that one dropped; more are closed at once and counted in ``refused``), two
    threads per connection, one ``chunk_bytes`` buffer per direction. Loopback only. `stop` closes
    the listener and every connection and joins the threads.
    """

    def __init__(self, port: int, target_port: int, max_connections: int = 4, chunk_bytes: int = 1 << 16):
        self.port, self.target_port = port, target_port
        self.max_connections, self.chunk_bytes = max_connections, chunk_bytes
        self.up = self.down = self.connections = self.refused = 0
        self._lock, self._stopping = threading.Lock(), threading.Event()
        self._open: set[socket.socket] = set()
        self._active = 0
        self._threads: list[threading.Thread] = []
        self._listener = socket.create_server((LOOPBACK, port), backlog=max_connections)
        self._listener.settimeout(0.2)
        self._accepting = threading.Thread(target=self._accept_loop, name=f"relay-{port}", daemon=True)
        self._accepting.start()

    def _accept_loop(self) -> None:
        while not self._stopping.is_set():
            try:
                conn, _ = self._listener.accept()
            except TimeoutError:
                continue
            except OSError:
                return  # the listener was closed
            with self._lock:
                full = self._active >= self.max_connections
                if full:
                    self.refused += 1
            if full:
                conn.close()
                continue
            try:
                upstream = socket.create_connection((LOOPBACK, self.target_port), timeout=2.0)
            except OSError:
                conn.close()  # the target is not up (yet): the router retries
                continue
            pair = (conn, upstream)
            for s in pair:
                s.settimeout(None)
                s.setsockopt(socket.IPPROTO_TCP, socket.TCP_NODELAY, 1)
            with self._lock:
                self.connections += 1
                self._active += 1
                self._open.update(pair)
                self._threads = [t for t in self._threads if t.is_alive()]
                done = threading.Event()
                for src, dst, direction in ((conn, upstream, "up"), (upstream, conn, "down")):
                    t = threading.Thread(target=self._pump, args=(src, dst, direction, pair, done), daemon=True,
                                         name=f"relay-{self.port}-{direction}")
                    self._threads.append(t)
                    t.start()

    def _pump(self, src: socket.socket, dst: socket.socket, direction: str, pair, done: threading.Event) -> None:
        try:
            while True:
                data = src.recv(self.chunk_bytes)
                if not data:
                    break
                with self._lock:
                    setattr(self, direction, getattr(self, direction) + len(data))
                dst.sendall(data)
        except OSError:
            pass
        finally:  # one side ended: end the other too, and count the connection closed once
            for s in pair:
                try:
                    s.shutdown(socket.SHUT_RDWR)
                except OSError:
                    pass
            with self._lock:
                if not done.is_set():
                    done.set()
                    self._active -= 1
                    for s in pair:
                        self._open.discard(s)
                        s.close()

    def stop(self, timeout_s: float = 5.0) -> None:
        self._stopping.set()
        self._listener.close()
        self._accepting.join(timeout_s)
        with self._lock:
            sockets, threads = list(self._open), list(self._threads)
        for s in sockets:
            try:
                s.shutdown(socket.SHUT_RDWR)
            except OSError:
                pass
        for t in threads:
            t.join(timeout_s)

    def report(self) -> dict:
        with self._lock:
            return {"site_to_cloud_bytes": self.up, "cloud_to_site_bytes": self.down, "connections": self.connections,
                    "refused_connections": self.refused}


@dataclass
class Network:
    """The open routers and relays of a run (see `open_network`)."""

    plan: Plan
    sessions: dict = field(default_factory=dict)  # router name → its zenoh.Session
    relays: dict[str, ByteRelay] = field(default_factory=dict)  # site → its relay to the cloud router


@contextmanager
def open_network(p: Plan, watcher) -> Iterator[Network]:
    """Open the plan's routers (the cloud one first, then each site's relay and router), each with its
    watcher subscription (`watcher.on(name)`), for the ``with`` block; on the way out the subscriptions go,
    then the site routers, the relays and the cloud router."""
    from common.zenoh_session import embedded_router

    net = Network(p)
    with ExitStack() as stack:
        for r in p.routers:  # the cloud (or single) router comes first
            extra = None
            if r.relay_port is not None:
                relay = ByteRelay(r.relay_port, p.cloud.port)
                stack.callback(relay.stop)  # after the site router closed (exit stack: last in, first out)
                net.relays[r.site] = relay
                extra = {"connect/endpoints": [endpoint(r.relay_port)], "connect/timeout_ms": -1,
                         "connect/exit_on_failure": False,
                         "connect/retry": {"period_init_ms": 200, "period_max_ms": 2000, "period_increase_factor": 2}}
            session = stack.enter_context(embedded_router([r.endpoint], extra))
            net.sessions[r.name] = session
            for key in r.watch.split():  # the single router's watcher: the edge and the cloud keys, not the viewers'
                stack.callback(session.declare_subscriber(key, watcher.on(r.name)).undeclare)
            event(log, "router_started", name=r.name, listen=r.endpoint, watch=r.watch,
                  uplink=endpoint(r.relay_port) if r.relay_port else None)
        yield net


def edge_cloud_report(p: Plan, net: Network, router_links: dict, update_bytes: dict[str, int]) -> dict:
    """Per site: the bytes its link to the cloud router carried each way (relay counts), beside the VI->ET
    bytes its router's watcher saw (experience and clocks, which should stay at the site) and the bytes
    of its updates the cloud router's watcher saw (which must cross)."""
    out = {}
    for r in p.routers:
        if r.site is None:
            continue
        link = net.relays[r.site].report()
        at_edge = router_links.get(r.name, {}).get("VI->ET", {}).get("bytes", 0)
        out[r.site] = {**link, "experience_bytes_at_edge": at_edge, "update_bytes_at_cloud": update_bytes.get(r.site, 0),
                       "site_to_cloud_per_experience_byte": round(link["site_to_cloud_bytes"] / at_edge, 4) if at_edge else None}
    return out
