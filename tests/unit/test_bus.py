"""The bus port (common/bus.py): both adapters keep the same contract, and the in-memory keys match as Zenoh's do.

The contract tests run once over an :class:`InMemoryNetwork` and once over Zenoh (an embedded router on
a free loopback port, two client sessions), so a daemon that works over one works over the other.
"""

from __future__ import annotations

import contextlib
import time

import pytest
import zenoh
from hypothesis import given, settings
from hypothesis import strategies as st

from common.bus import InMemoryNetwork, ZenohBus, get_latest, key_matches
from common.config import ZenohParams
from common.zenoh_session import embedded_router, free_tcp_port, open_session


@contextlib.contextmanager
def in_memory():
    network = InMemoryNetwork()
    yield network.bus("a"), network.bus("b")


@contextlib.contextmanager
def over_zenoh():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    params = ZenohParams(connect=(endpoint,))
    with embedded_router([endpoint]), open_session(params, connect_timeout_s=5) as s1, open_session(params, connect_timeout_s=5) as s2:
        yield ZenohBus(s1), ZenohBus(s2)


def eventually(predicate, timeout_s: float = 5.0) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            return False
        time.sleep(0.01)
    return True


@pytest.fixture(params=["in_memory", "zenoh"])
def pair(request):
    with (in_memory() if request.param == "in_memory" else over_zenoh()) as buses:
        yield buses


def test_puts_reach_the_subscribers_whose_expression_matches(pair):
    a, b = pair
    got = []
    handle = b.subscribe("ducf/edge/A/**", lambda m: got.append((m.key, bytes(m.payload))))
    time.sleep(0.2)  # a Zenoh subscription takes a moment to reach the router
    a.put("ducf/edge/A/vehicle/v1/experience", b"one")
    a.put("ducf/edge/B/clock", b"other site")
    a.put("ducf/edge/A", b"two")  # ** matches zero chunks too
    assert eventually(lambda: len(got) == 2), got
    assert sorted(got) == [("ducf/edge/A", b"two"), ("ducf/edge/A/vehicle/v1/experience", b"one")]
    handle.undeclare()
    time.sleep(0.2)
    a.put("ducf/edge/A", b"after")
    time.sleep(0.2)
    assert len(got) == 2


def test_a_served_key_answers_gets_with_their_parameters_and_none_means_no_reply(pair):
    a, b = pair
    b.serve("ducf/stats/et/A", lambda params: params.get("fields", "all").encode())
    b.serve("ducf/cloud/round", lambda params: None)
    time.sleep(0.2)
    assert get_latest(a, "ducf/stats/et/A?fields=rejected", timeout_s=3) == b"rejected"
    assert [m.key for m in a.get("ducf/stats/**", 2.0)] == ["ducf/stats/et/A"]
    assert get_latest(a, "ducf/cloud/round", timeout_s=0.5) is None


def test_liveliness_tokens_are_heard_coming_and_going_with_history(pair):
    a, b = pair
    token = a.declare_token("ducf/alive/et/A")
    time.sleep(0.2)
    seen = []
    b.watch("ducf/alive/et/*", lambda key, up: seen.append((key, up)))
    assert eventually(lambda: seen == [("ducf/alive/et/A", True)]), seen  # history: it was up before we watched
    token.undeclare()
    assert eventually(lambda: seen[-1:] == [("ducf/alive/et/A", False)]), seen


def test_a_publisher_knows_whether_anyone_subscribes(pair):
    a, b = pair
    publisher = a.publisher("ducf/view/A/snapshot", reliable=False)
    assert not publisher.matched()
    got = []
    handle = b.subscribe("ducf/view/*/snapshot", lambda m: got.append(bytes(m.payload)))
    assert eventually(publisher.matched)
    publisher.put(b"picture")
    assert eventually(lambda: got == [b"picture"])
    handle.undeclare()
    assert eventually(lambda: not publisher.matched())
    publisher.undeclare()


def test_a_callback_that_raises_loses_only_its_message(pair):
    a, b = pair
    got = []

    def fragile(m):
        if bytes(m.payload) == b"bad":
            raise RuntimeError("a bug in a handler")
        got.append(bytes(m.payload))

    b.subscribe("k/*", fragile)
    time.sleep(0.2)
    a.put("k/1", b"bad")
    a.put("k/2", b"good")
    assert eventually(lambda: got == [b"good"])


def test_a_queueing_network_delivers_only_when_told_and_a_disconnect_drops_a_nodes_tokens():
    network = InMemoryNetwork(deliver="queue")
    a, b = network.bus("a"), network.bus("b")
    got, alive = [], []
    b.subscribe("k", lambda m: got.append(m.payload))
    b.watch("alive/*", lambda key, up: alive.append((key, up)))
    a.declare_token("alive/a")
    a.put("k", b"1")
    a.put("k", b"2")
    assert got == [] and [e.payload for e in network.pending] == [b"1", b"2"]
    network.deliver(network.pending[1])  # out of order, and twice: a test decides
    network.deliver(network.pending[1])
    assert network.deliver_pending() == 2 and got == [b"2", b"2", b"1", b"2"]
    network.disconnect("a")
    assert alive == [("alive/a", True), ("alive/a", False)]
    with pytest.raises(ValueError):
        a.put("k/*", b"a put needs a concrete key")


chunk = st.sampled_from(["ducf", "edge", "A", "B", "vehicle", "v1", "experience", "x-y_z"])
expr_chunk = st.one_of(chunk, st.just("*"), st.just("**"))


@settings(max_examples=300, deadline=None)
@given(expr=st.lists(expr_chunk, min_size=1, max_size=5), key=st.lists(chunk, min_size=1, max_size=5))
def test_in_memory_key_matching_is_zenohs(expr, key):
    text = "/".join(expr).replace("**/**", "**")  # Zenoh refuses `**/**`: it is written `**`
    try:
        zenoh_expr = zenoh.KeyExpr(text)
    except zenoh.ZError:
        return
    assert key_matches(text, "/".join(key)) == zenoh_expr.intersects(zenoh.KeyExpr("/".join(key)))
