"""The secure profile on 127.0.0.1: mutual TLS and the role ACL of deploy/secure_profile.py.

Raw Zenoh sessions only (no DUCF daemons): certificates from deploy/make_certs.sh, a Python router
session with write_secure_router_config(), clients with client_tls_config(). Each "never arrives"
check is paired with a control message that does arrive, so a silent link cannot pass for a denial.
"""

from __future__ import annotations

import json
import queue
import time
from contextlib import ExitStack
from pathlib import Path

import pytest
import zenoh

from common import keys
from common.config import ZenohParams
from common.zenoh_session import free_tcp_port, get_latest, make_config, wait_matching
from deploy.secure_profile import client_tls_config, to_zenoh_config, trainer_cn, vehicle_cn, write_secure_router_config
from tests.integration.harness import make_certs

pytestmark = [pytest.mark.integration, pytest.mark.timeout(60)]

INTERSECTIONS = ["A", "B"]
ARRIVE_S = 5.0   # how long a message that must arrive may take
DENIED_S = 1.5   # how long we watch for a message that must never arrive
CONNECT_S = 1.5  # how long a client that must be refused may try


@pytest.fixture(scope="module")
def certs(tmp_path_factory) -> Path:
    return make_certs(tmp_path_factory.mktemp("certs"), *INTERSECTIONS)


@pytest.fixture(scope="module")
def rogue_certs(tmp_path_factory) -> Path:
    """Another CA's certificates, with the very same common names."""
    return make_certs(tmp_path_factory.mktemp("rogue"), "A")


@pytest.fixture(scope="module")
def router(certs):
    endpoint = f"tls/127.0.0.1:{free_tcp_port()}"
    conf = write_secure_router_config(certs, endpoint, INTERSECTIONS)
    assert conf["transport"]["shared_memory"]["enabled"] is False
    with zenoh.open(to_zenoh_config(conf)):
        yield endpoint


def client_conf(endpoint: str, tls: dict, timeout_s: float = ARRIVE_S) -> zenoh.Config:
    conf = zenoh.Config()
    settings = {
        "mode": "client",
        "connect/endpoints": [endpoint],
        "connect/timeout_ms": int(timeout_s * 1000),
        "scouting/multicast/enabled": False,
        "transport/shared_memory/enabled": False,
        **tls,
    }
    for key, value in settings.items():
        conf.insert_json5(key, json.dumps(value))
    return conf


class Clients:
    """Sessions by common name, closed together (``with`` block)."""

    def __init__(self, endpoint: str, cert_dir: Path):
        self.endpoint, self.cert_dir, self.stack = endpoint, cert_dir, ExitStack()

    def __enter__(self) -> "Clients":
        self.stack.__enter__()
        return self

    def __exit__(self, *exc) -> None:
        self.stack.__exit__(*exc)

    def open(self, cn: str) -> zenoh.Session:
        return self.stack.enter_context(zenoh.open(client_conf(self.endpoint, client_tls_config(self.cert_dir, cn))))


class Inbox:
    """Every sample a subscriber got, as (key, payload); keep the object: it holds the subscriber."""

    def __init__(self, session: zenoh.Session, key_expr: str):
        self.q: queue.Queue = queue.Queue()
        self.seen: list[tuple[str, bytes]] = []
        self.sub = session.declare_subscriber(key_expr, lambda s: self.q.put((str(s.key_expr), s.payload.to_bytes())))

    def wait_for(self, item: tuple[str, bytes], timeout_s: float = ARRIVE_S) -> None:
        """Fail unless ``item`` has arrived within ``timeout_s``."""
        deadline = time.monotonic() + timeout_s
        while item not in self.seen:
            left = deadline - time.monotonic()
            assert left > 0, f"{item} did not arrive within {timeout_s} s; got {self.seen}"
            try:
                self.seen.append(self.q.get(timeout=left))
            except queue.Empty:
                continue

    def payloads(self) -> list[bytes]:
        """Every payload so far."""
        while not self.q.empty():
            self.seen.append(self.q.get_nowait())
        return [payload for _, payload in self.seen]


def put_when_matched(session: zenoh.Session, key: str, payload: bytes) -> None:
    pub = session.declare_publisher(key, congestion_control=zenoh.CongestionControl.BLOCK)
    assert wait_matching(pub, ARRIVE_S), f"no subscriber for {key} became visible to the publisher"
    pub.put(payload)
    pub.undeclare()


def test_trainer_receives_experience_of_its_vehicles(router, certs):
    key = keys.experience("A", "7")
    with Clients(router, certs) as c:
        trainer, vehicle = c.open(trainer_cn("A")), c.open(vehicle_cn("A"))
        inbox = Inbox(trainer, keys.experience_all("A"))
        put_when_matched(vehicle, key, b"experience-7")
        inbox.wait_for((key, b"experience-7"))
        assert inbox.payloads() == [b"experience-7"]


def test_daemon_config_from_zenoh_params_connects(router, certs):
    """common.zenoh_session.make_config maps [zenoh] tls_* to what the router demands."""
    params = ZenohParams(connect=(router,), tls_root_ca=str(certs / "ca.pem"),
                         tls_cert=str(certs / "vehicle-A.pem"), tls_key=str(certs / "vehicle-A.key"))
    key = keys.edge_metrics("A")
    with Clients(router, certs) as c, zenoh.open(make_config(params, connect_timeout_s=ARRIVE_S)) as vehicle:
        inbox = Inbox(c.open("aggregator"), keys.edge_metrics_all())
        put_when_matched(vehicle, key, b"metrics")
        inbox.wait_for((key, b"metrics"))


@pytest.mark.parametrize("case", ["no client certificate", "plain tcp", "certificate of another CA"])
def test_client_without_a_valid_certificate_cannot_connect(router, certs, rogue_certs, case):
    tls = {
        "no client certificate": {"transport/link/tls/root_ca_certificate": str(certs / "ca.pem")},
        "plain tcp": {},
        # the right CN and the router's CA to check the server with, but signed by another CA
        "certificate of another CA": {**client_tls_config(rogue_certs, "aggregator"),
                                      "transport/link/tls/root_ca_certificate": str(certs / "ca.pem")},
    }[case]
    endpoint = router.replace("tls/", "tcp/") if case == "plain tcp" else router
    started = time.monotonic()
    with pytest.raises(zenoh.ZError):
        with zenoh.open(client_conf(endpoint, tls, timeout_s=CONNECT_S)):
            pass
    assert time.monotonic() - started < CONNECT_S + 5


def test_vehicle_cannot_publish_outside_its_own_keys(router, certs):
    forged = b"forged"
    block = zenoh.CongestionControl.BLOCK
    with Clients(router, certs) as c:
        trainer_a, trainer_b = c.open(trainer_cn("A")), c.open(trainer_cn("B"))
        vehicle_a, vehicle_b = c.open(vehicle_cn("A")), c.open(vehicle_cn("B"))
        aggregator, aggregator_2 = c.open("aggregator"), c.open("aggregator")
        exp_a, exp_b = Inbox(trainer_a, keys.experience_all("A")), Inbox(trainer_b, keys.experience_all("B"))
        model_at_trainer, model_at_aggregator = Inbox(trainer_b, keys.cloud_model()), Inbox(aggregator_2, keys.cloud_model())
        round_at_trainer = Inbox(trainer_b, keys.CLOUD_ROUND)

        def controls(n: int) -> None:
            """Messages that must arrive: every watching subscriber is live, and so is vehicle-A's link."""
            tag = f"control {n}".encode()
            put_when_matched(vehicle_a, keys.experience("A", "7"), tag)
            put_when_matched(vehicle_b, keys.experience("B", "8"), tag)
            put_when_matched(aggregator, keys.cloud_model(), tag)
            put_when_matched(aggregator, keys.CLOUD_ROUND, tag)
            exp_a.wait_for((keys.experience("A", "7"), tag))
            exp_b.wait_for((keys.experience("B", "8"), tag))
            model_at_trainer.wait_for((keys.cloud_model(), tag))
            model_at_aggregator.wait_for((keys.cloud_model(), tag))
            round_at_trainer.wait_for((keys.CLOUD_ROUND, tag))

        controls(1)  # the router knows every subscriber before anything is forged
        vehicle_a.put(keys.experience("B", "7"), forged, congestion_control=block)
        vehicle_a.put(keys.cloud_model(), forged, congestion_control=block)
        vehicle_a.put(keys.CLOUD_ROUND, forged, congestion_control=block)
        trainer_a.put(keys.CLOUD_ROUND, forged, congestion_control=block)
        trainer_a.put(keys.cloud_model(), forged, congestion_control=block)
        controls(2)  # sent after the forged ones on the same links
        time.sleep(DENIED_S)

        for inbox in (exp_a, exp_b, model_at_trainer, model_at_aggregator, round_at_trainer):
            assert forged not in inbox.payloads(), f"a forged message reached {inbox.sub.key_expr}"
        del exp_a, exp_b, model_at_trainer, model_at_aggregator, round_at_trainer


def test_only_the_aggregator_publishes_the_round_and_model(router, certs):
    with Clients(router, certs) as c:
        trainers = [c.open(trainer_cn(x)) for x in INTERSECTIONS]
        aggregator = c.open("aggregator")
        inboxes = [(Inbox(t, keys.CLOUD_ROUND), Inbox(t, keys.cloud_model())) for t in trainers]
        put_when_matched(aggregator, keys.CLOUD_ROUND, b"round 3")
        put_when_matched(aggregator, keys.cloud_model(), b"model 3")
        for rounds, models in inboxes:
            rounds.wait_for((keys.CLOUD_ROUND, b"round 3"))
            models.wait_for((keys.cloud_model(), b"model 3"))
        del inboxes


def test_vehicle_gets_only_its_own_intersections_model(router, certs):
    with Clients(router, certs) as c:
        trainer = c.open(trainer_cn("A"))
        queryable = trainer.declare_queryable(keys.edge_model("A"), lambda q: q.reply(keys.edge_model("A"), b"model A"))
        assert get_latest(c.open(vehicle_cn("A")), keys.edge_model("A"), timeout_s=ARRIVE_S) == b"model A"
        assert get_latest(c.open(vehicle_cn("B")), keys.edge_model("A"), timeout_s=DENIED_S) is None
        del queryable


def test_vehicle_follows_the_cloud_model(router, certs):
    """With no trainer alive a vehicle drives the aggregator's newest global model: it may subscribe to it
    and get it (but still not publish it: see above)."""
    with Clients(router, certs) as c:
        vehicle, aggregator = c.open(vehicle_cn("A")), c.open("aggregator")
        models = Inbox(vehicle, keys.cloud_model())
        put_when_matched(aggregator, keys.cloud_model(), b"model 4")
        models.wait_for((keys.cloud_model(), b"model 4"))
        queryable = aggregator.declare_queryable(keys.cloud_model(), lambda q: q.reply(keys.cloud_model(), b"model 5"))
        assert get_latest(vehicle, keys.cloud_model(), timeout_s=ARRIVE_S) == b"model 5"
        del models, queryable


def test_trainer_cannot_send_another_intersections_update(router, certs):
    with Clients(router, certs) as c:
        trainer_a, trainer_b, aggregator = c.open(trainer_cn("A")), c.open(trainer_cn("B")), c.open("aggregator")
        updates = Inbox(aggregator, keys.cloud_update_all())
        put_when_matched(trainer_b, keys.cloud_update("B"), b"control B")
        updates.wait_for((keys.cloud_update("B"), b"control B"))
        trainer_a.put(keys.cloud_update("B"), b"forged", congestion_control=zenoh.CongestionControl.BLOCK)
        put_when_matched(trainer_a, keys.cloud_update("A"), b"control A")  # after the forged one, on the same link
        updates.wait_for((keys.cloud_update("A"), b"control A"))
        time.sleep(DENIED_S)
        assert b"forged" not in updates.payloads()
        del updates


def test_liveliness_tokens_only_under_ones_own_role(router, certs):
    events: queue.Queue = queue.Queue()
    with Clients(router, certs) as c:
        aggregator, vehicle = c.open("aggregator"), c.open(vehicle_cn("A"))
        watcher = aggregator.liveliness().declare_subscriber(keys.ALIVE_ALL, lambda s: events.put(str(s.key_expr)),
                                                             history=True)
        forged = vehicle.liveliness().declare_token(keys.alive(keys.ROLE_ET, "B"))
        own = vehicle.liveliness().declare_token(keys.alive(keys.ROLE_VI, "A"))
        assert events.get(timeout=ARRIVE_S) == keys.alive(keys.ROLE_VI, "A")
        time.sleep(DENIED_S)
        assert events.empty()
        del watcher, forged, own


def test_the_monitor_sees_what_the_dashboard_shows_and_no_experience(router, certs):
    """`ducf dashboard` with the monitor's certificate: a vehicle's snapshot reaches it (the vehicle may
    put it, and its publisher sees the subscriber, which is what makes it send), so do the cloud's round
    and a trainer's threshold; a vehicle's experience does not, though its trainer gets it."""
    with Clients(router, certs) as c:
        vehicle, trainer, aggregator, monitor = c.open(vehicle_cn("A")), c.open(trainer_cn("A")), c.open("aggregator"), c.open("monitor")
        views, rounds, thresholds = Inbox(monitor, keys.snapshot_all()), Inbox(monitor, keys.CLOUD_ROUND), Inbox(monitor, "ducf/edge/*/threshold")
        spied, stored = Inbox(monitor, keys.experience_all("A")), Inbox(trainer, keys.experience_all("A"))
        put_when_matched(vehicle, keys.snapshot("A"), b"picture")
        put_when_matched(aggregator, keys.CLOUD_ROUND, b"round 3")
        put_when_matched(trainer, keys.edge_threshold("A"), b"th")
        views.wait_for((keys.snapshot("A"), b"picture"))
        rounds.wait_for((keys.CLOUD_ROUND, b"round 3"))
        thresholds.wait_for((keys.edge_threshold("A"), b"th"))
        put_when_matched(vehicle, keys.experience("A", "7"), b"experience-7")
        stored.wait_for((keys.experience("A", "7"), b"experience-7"))
        time.sleep(DENIED_S)
        assert spied.payloads() == []
        del views, rounds, thresholds, spied, stored
