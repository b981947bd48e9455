"""The bus port: what DUCF's daemons need from Zenoh, behind one small interface, with two adapters.

A daemon needs five things of its bus, and nothing else:

* ``put(key, payload)`` — publish bytes on a key (``reliable`` blocks under congestion, else drops);
* ``subscribe(key_expr, on_message)`` — every put on a matching key, as a :class:`Message`;
* ``serve(key, answer)`` / ``get(selector)`` — answer gets on a key (the newest model, the open round,
  stats), and ask for those answers;
* ``declare_token(key)`` / ``watch(key_expr, on_change)`` — liveliness: say "I am up" for as long as
  the token lives, and hear tokens appear and vanish (``history`` replays those already up);
* ``publisher(key)`` — a declared publisher that knows whether anyone subscribes (Zenoh's matching
  status), for messages worth sending only while someone watches (the dashboard's snapshots).

:class:`ZenohBus` is the adapter over a ``zenoh.Session`` (the daemons in production).
:class:`InMemoryNetwork` is a broker inside one process; each :meth:`InMemoryNetwork.bus` is one
participant's port on it. It delivers puts at once (``deliver="now"``: three tiers in one process,
each in its thread) or keeps them in :attr:`InMemoryNetwork.pending` until a test delivers, drops,
duplicates or reorders them (``deliver="queue"``: the protocol state-machine test). Key expressions
follow Zenoh's: ``*`` is one chunk, ``**`` any number of chunks (zero included).

Payloads handed to subscribers are bytes-like with a length (Zenoh's ``ZBytes``, or ``bytes``):
receivers check the length before they copy (common/codec.py), so the port never copies for them.
"""

from __future__ import annotations

import logging
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from typing import Any, Protocol

log = logging.getLogger(__name__)


@dataclass(frozen=True, slots=True)
class Message:
    """One put as a subscriber sees it: the concrete key and the payload (``bytes`` or ``zenoh.ZBytes``)."""

    key: str
    payload: Any


def payload_bytes(payload: Any) -> bytes:
    """The payload as ``bytes`` (a copy out of Zenoh's buffer for ``ZBytes``; ``bytes`` as they are)."""
    return payload if isinstance(payload, bytes) else bytes(payload)


class Handle(Protocol):
    def undeclare(self) -> None: ...


class Publisher(Protocol):
    def put(self, payload: bytes) -> None: ...

    def matched(self) -> bool:
        """Whether some subscriber matches the publisher's key now."""

    def undeclare(self) -> None: ...


Answer = Callable[[dict[str, str]], "bytes | None"]  # the get's parameters (``?fields=a,b``) → a reply, or none


class Bus(Protocol):
    """The port. Callbacks may run on any thread; they must not raise (the adapters log and drop what they raise).

    ``may_answer_later`` says whether a get that found no answer may find one when asked again (another
    process or thread may declare its queryable meanwhile): :func:`get_latest` retries only then.
    """

    may_answer_later: bool

    def put(self, key: str, payload: bytes, *, reliable: bool = True) -> None: ...

    def subscribe(self, key_expr: str, on_message: Callable[[Message], None]) -> Handle: ...

    def serve(self, key: str, answer: Answer) -> Handle: ...

    def get(self, selector: str, timeout_s: float) -> list[Message]: ...

    def declare_token(self, key: str) -> Handle: ...

    def watch(self, key_expr: str, on_change: Callable[[str, bool], None], *, history: bool = True) -> Handle: ...

    def publisher(self, key: str, *, reliable: bool = True) -> Publisher: ...


def get_latest(bus: Bus, key: str, *, timeout_s: float = 2.0, retry_s: float = 0.1) -> bytes | None:
    """The first reply to a get on ``key``, retried until ``timeout_s`` (a fresh queryable may not answer
    yet) where the bus may answer later; None when nothing answered."""
    deadline = time.monotonic() + timeout_s
    while True:
        replies = bus.get(key, max(deadline - time.monotonic(), 0.01))
        if replies:
            return payload_bytes(replies[0].payload)
        if not bus.may_answer_later or time.monotonic() + retry_s >= deadline:
            return None
        log.debug("get %s: no reply yet, retrying", key)
        time.sleep(retry_s)


def _guarded(callback: Callable, what: str) -> Callable:
    def call(*args) -> None:
        try:
            callback(*args)
        except Exception:  # a callback must not raise into the transport: log it, drop the message
            log.exception("%s callback failed", what)
    return call


# ---------------------------------------------------------------------------------------------- Zenoh
class ZenohBus:
    """The port over an open ``zenoh.Session`` (the session's owner closes it)."""

    may_answer_later = True

    def __init__(self, session):
        import zenoh

        self.session, self._zenoh = session, zenoh

    def _cc(self, reliable: bool):
        cc = self._zenoh.CongestionControl
        return cc.BLOCK if reliable else cc.DROP

    def put(self, key: str, payload: bytes, *, reliable: bool = True) -> None:
        self.session.put(key, payload, congestion_control=self._cc(reliable))

    def subscribe(self, key_expr: str, on_message: Callable[[Message], None]) -> Handle:
        call = _guarded(on_message, key_expr)
        return self.session.declare_subscriber(key_expr, lambda s: call(Message(str(s.key_expr), s.payload)))

    def serve(self, key: str, answer: Answer) -> Handle:
        call = _guarded(lambda q: (lambda p: None if p is None else q.reply(key, p))(answer(dict(q.parameters))), key)
        return self.session.declare_queryable(key, call)

    def get(self, selector: str, timeout_s: float) -> list[Message]:
        out = []
        for reply in self.session.get(selector, timeout=max(timeout_s, 0.01)):
            if reply.ok is not None:
                out.append(Message(str(reply.ok.key_expr), reply.ok.payload.to_bytes()))
            else:
                log.warning("get %s: error reply %r", selector, reply.err.payload.to_bytes()[:200])
        return out

    def declare_token(self, key: str) -> Handle:
        return self.session.liveliness().declare_token(key)

    def watch(self, key_expr: str, on_change: Callable[[str, bool], None], *, history: bool = True) -> Handle:
        call, put = _guarded(on_change, key_expr), self._zenoh.SampleKind.PUT
        return self.session.liveliness().declare_subscriber(key_expr, lambda s: call(str(s.key_expr), s.kind == put),
                                                            history=history)

    def publisher(self, key: str, *, reliable: bool = True) -> Publisher:
        return _ZenohPublisher(self.session.declare_publisher(key, congestion_control=self._cc(reliable)))


class _ZenohPublisher:
    def __init__(self, publisher):
        self._publisher = publisher

    def put(self, payload: bytes) -> None:
        self._publisher.put(payload)

    def matched(self) -> bool:
        return bool(self._publisher.matching_status.matching)

    def undeclare(self) -> None:
        self._publisher.undeclare()


# ---------------------------------------------------------------------------------------------- in memory
def key_matches(expr: str, key: str) -> bool:
    """Whether the key expression ``expr`` (``*`` one chunk, ``**`` any chunks) matches the concrete ``key``."""
    return _match(expr.split("/"), key.split("/"))


def _match(pattern: list[str], chunks: list[str]) -> bool:
    if not pattern:
        return not chunks
    head = pattern[0]
    if head == "**":
        return any(_match(pattern[1:], chunks[i:]) for i in range(len(chunks) + 1))
    if not chunks:
        return False
    return (head == "*" or head == chunks[0]) and _match(pattern[1:], chunks[1:])


def exprs_intersect(a: str, b: str) -> bool:
    """Whether two key expressions, one of them concrete, can match the same key (a get on a wildcard
    selector reaching a queryable on a concrete key, or the other way round)."""
    return key_matches(a, b) if "*" not in b else key_matches(b, a)


@dataclass
class Envelope:
    """A put waiting for delivery on a queueing network: who sent it, where to, what."""

    sender: str
    key: str
    payload: bytes


@dataclass
class _Entry:
    owner: str
    expr: str
    callback: Callable
    alive: bool = True

    def undeclare(self) -> None:
        self.alive = False


class InMemoryNetwork:
    """A Zenoh-like broker inside one process: subscriptions, queryables and liveliness tokens by key
    expression. ``deliver="now"`` calls subscribers inside ``put`` (on the putting thread);
    ``deliver="queue"`` appends an :class:`Envelope` to :attr:`pending` for the test to deliver."""

    def __init__(self, deliver: str = "now"):
        if deliver not in ("now", "queue"):
            raise ValueError(f"deliver must be 'now' or 'queue', not {deliver!r}")
        self.deliver_now = deliver == "now"
        self.pending: list[Envelope] = []
        self.bytes_put: dict[str, int] = {}  # per sender: what a node put on the bus (its traffic)
        self._subs: list[_Entry] = []
        self._queryables: list[_Entry] = []
        self._watchers: list[_Entry] = []
        self._tokens: dict[str, int] = {}  # key → how many live tokens
        self._live_tokens: list[_Token] = []
        self._lock = threading.RLock()

    def bus(self, name: str) -> InMemoryBus:
        """The port of one participant (a daemon, a test) named ``name``."""
        return InMemoryBus(self, name)

    # -- puts
    def put(self, sender: str, key: str, payload: bytes) -> None:
        if "*" in key:
            raise ValueError(f"put on a key expression with a wildcard: {key!r}")
        envelope = Envelope(sender, key, bytes(payload))
        with self._lock:
            self.bytes_put[sender] = self.bytes_put.get(sender, 0) + len(payload)
            if not self.deliver_now:
                self.pending.append(envelope)
                return
        self.deliver(envelope)

    def deliver(self, envelope: Envelope) -> int:
        """Hand one put to every live matching subscriber; how many got it."""
        with self._lock:
            subs = [s for s in self._subs if s.alive and key_matches(s.expr, envelope.key)]
        for s in subs:
            s.callback(Message(envelope.key, envelope.payload))
        return len(subs)

    def deliver_pending(self) -> int:
        """Deliver queued puts in order until none is left, those their delivery puts included; how many."""
        n = 0
        while self.pending:
            with self._lock:
                envelope = self.pending.pop(0)
            self.deliver(envelope)
            n += 1
        return n

    def subscribe(self, owner: str, expr: str, callback: Callable[[Message], None]) -> _Entry:
        entry = _Entry(owner, expr, _guarded(callback, expr))
        with self._lock:
            self._subs.append(entry)
        return entry

    def has_subscriber(self, key: str) -> bool:
        with self._lock:
            return any(s.alive and key_matches(s.expr, key) for s in self._subs)

    # -- gets
    def serve(self, owner: str, key: str, answer: Answer) -> _Entry:
        entry = _Entry(owner, key, answer)
        with self._lock:
            self._queryables.append(entry)
        return entry

    def get(self, selector: str) -> list[Message]:
        expr, _, query = selector.partition("?")
        params = dict(p.partition("=")[::2] for p in query.split(";") if p) if query else {}
        with self._lock:
            targets = [q for q in self._queryables if q.alive and exprs_intersect(expr, q.expr)]
        out = []
        for q in targets:
            try:
                reply = q.callback(params)
            except Exception:
                log.exception("queryable %s failed", q.expr)
                continue
            if reply is not None:
                out.append(Message(q.expr, bytes(reply)))
        return out

    # -- liveliness
    def declare_token(self, owner: str, key: str) -> _Token:
        token = _Token(self, key, owner)
        with self._lock:
            self._live_tokens.append(token)
            first = self._tokens.get(key, 0) == 0
            self._tokens[key] = self._tokens.get(key, 0) + 1
            watchers = [w for w in self._watchers if w.alive and key_matches(w.expr, key)] if first else []
        for w in watchers:
            w.callback(key, True)
        return token

    def _drop_token(self, token: _Token) -> None:
        key = token.key
        with self._lock:
            self._live_tokens.remove(token)
            self._tokens[key] -= 1
            last = self._tokens[key] == 0
            if last:
                del self._tokens[key]
            watchers = [w for w in self._watchers if w.alive and key_matches(w.expr, key)] if last else []
        for w in watchers:
            w.callback(key, False)

    def watch(self, owner: str, expr: str, on_change: Callable[[str, bool], None], history: bool) -> _Entry:
        entry = _Entry(owner, expr, _guarded(on_change, expr))
        with self._lock:
            self._watchers.append(entry)
            up = [k for k in self._tokens if key_matches(expr, k)] if history else []
        for key in up:
            entry.callback(key, True)
        return entry

    def disconnect(self, owner: str) -> None:
        """What a crash does: every declaration of ``owner`` vanishes (its tokens go, watchers hear it)."""
        with self._lock:
            for table in (self._subs, self._queryables, self._watchers):
                for e in table:
                    if e.owner == owner:
                        e.alive = False
            self._subs = [e for e in self._subs if e.alive]
            self._queryables = [e for e in self._queryables if e.alive]
            self._watchers = [e for e in self._watchers if e.alive]
            tokens = [t for t in self._live_tokens if t.owner == owner]
        for t in tokens:
            t.undeclare()


class _Token:
    def __init__(self, network: InMemoryNetwork, key: str, owner: str):
        self.network, self.key, self.owner, self.alive = network, key, owner, True

    def undeclare(self) -> None:
        if self.alive:
            self.alive = False
            self.network._drop_token(self)


@dataclass
class _InMemoryPublisher:
    bus: InMemoryBus
    key: str

    def put(self, payload: bytes) -> None:
        self.bus.put(self.key, payload)

    def matched(self) -> bool:
        return self.bus.network.has_subscriber(self.key)

    def undeclare(self) -> None:
        pass


@dataclass
class InMemoryBus:
    """One participant's port on an :class:`InMemoryNetwork`."""

    network: InMemoryNetwork
    name: str
    puts: dict[str, int] = field(default_factory=dict)  # per key: how many puts this participant made

    @property
    def may_answer_later(self) -> bool:
        """On a queueing network nothing happens between a test's steps: a get unanswered now stays so."""
        return self.network.deliver_now

    def put(self, key: str, payload: bytes, *, reliable: bool = True) -> None:
        self.puts[key] = self.puts.get(key, 0) + 1
        self.network.put(self.name, key, payload)

    def subscribe(self, key_expr: str, on_message: Callable[[Message], None]) -> Handle:
        return self.network.subscribe(self.name, key_expr, on_message)

    def serve(self, key: str, answer: Answer) -> Handle:
        return self.network.serve(self.name, key, answer)

    def get(self, selector: str, timeout_s: float) -> list[Message]:
        return self.network.get(selector)

    def declare_token(self, key: str) -> Handle:
        return self.network.declare_token(self.name, key)

    def watch(self, key_expr: str, on_change: Callable[[str, bool], None], *, history: bool = True) -> Handle:
        return self.network.watch(self.name, key_expr, on_change, history)

    def publisher(self, key: str, *, reliable: bool = True) -> Publisher:
        return _InMemoryPublisher(self, key)
