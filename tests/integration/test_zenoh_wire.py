"""The wire layer over a real Zenoh router on 127.0.0.1: pub/sub of encoded messages and a model get."""

from __future__ import annotations

import queue
import threading

import numpy as np
import pytest
import zenoh

from common import keys
from common.codec import decode, encode, weights_to_wire
from common.config import ZenohParams
from common.codec import decode_experiences
from common.messages import EdgeModel, experience_records
from common.policy import NumpyPolicy, initial_arrays
from common.zenoh_session import (
    declare_publisher, embedded_router, free_tcp_port, get_latest, open_session, run_embedded_router,
    wait_matching,
)

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]


def test_pub_sub_and_get_through_embedded_router():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    client = ZenohParams(connect=(endpoint,))
    exp = experience_records(np.arange(24.0), [0.5], None, sim_time=0.1, model_version=1)
    model = EdgeModel(intersection="x1", version=1, weights=weights_to_wire(initial_arrays(0)))
    received: queue.Queue = queue.Queue()

    def on_sample(sample: zenoh.Sample) -> None:
        received.put((str(sample.key_expr), sample.payload.to_bytes()))

    with embedded_router([endpoint]), open_session(client) as et, open_session(client) as vi:
        sub_exp = et.declare_subscriber(keys.experience_all("x1"), on_sample)
        sub_model = vi.declare_subscriber(keys.edge_model("x1"), on_sample)
        queryable = et.declare_queryable(keys.edge_model("x1"), lambda q: q.reply(keys.edge_model("x1"), encode(model)))

        pub_exp = declare_publisher(vi, keys.experience("x1", "v1"), reliable=False)
        pub_model = declare_publisher(et, keys.edge_model("x1"), reliable=True)
        assert wait_matching(pub_exp, 5) and wait_matching(pub_model, 5)
        pub_exp.put(exp.tobytes())
        pub_model.put(encode(model))

        got = dict(received.get(timeout=5) for _ in range(2))
        assert set(got) == {keys.experience("x1", "v1"), keys.edge_model("x1")}
        assert decode_experiences(got[keys.experience("x1", "v1")]).tobytes() == exp.tobytes()
        assert decode(got[keys.edge_model("x1")], EdgeModel) == model

        payload = get_latest(vi, keys.edge_model("x1"), timeout_s=5)
        assert payload is not None
        fetched = decode(payload, EdgeModel)
        assert fetched == model
        assert NumpyPolicy(fetched.weights)(exp["values"][:, :24]).shape == (1,)
        assert get_latest(vi, keys.cloud_model(), timeout_s=0.3) is None  # nobody serves it
        del sub_exp, sub_model, queryable
    assert et.is_closed() and vi.is_closed()


def test_liveliness_token_seen_through_router():
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    client = ZenohParams(connect=(endpoint,))
    events: queue.Queue = queue.Queue()
    with embedded_router([endpoint]), open_session(client) as watcher, open_session(client) as node:
        sub = watcher.liveliness().declare_subscriber(
            keys.ALIVE_ALL, lambda s: events.put((s.kind, str(s.key_expr))), history=True)
        token = node.liveliness().declare_token(keys.alive(keys.ROLE_ET, "x1"))
        kind, key = events.get(timeout=5)
        assert kind == zenoh.SampleKind.PUT and keys.parse_alive_key(key) == (keys.ROLE_ET, "x1")
        token.undeclare()
        kind, _ = events.get(timeout=5)
        assert kind == zenoh.SampleKind.DELETE
        del sub


def test_client_started_before_router_waits_for_it():
    """Daemons may start in any order: a client opened first connects once the router is up."""
    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    stop = threading.Event()
    router = threading.Timer(0.3, run_embedded_router, args=([endpoint],), kwargs={"stop": stop})
    router.start()
    try:
        with open_session(ZenohParams(connect=(endpoint,)), connect_timeout_s=10) as session:
            assert session.info.routers_zid()
    finally:
        stop.set()
        router.join(timeout=10)
    assert not router.is_alive()
