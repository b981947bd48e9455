"""The vehicle snapshot message (what the dashboard draws) and the dashboard feed's trust boundary."""

from __future__ import annotations

import msgpack
import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from common import keys
from common.codec import CodecError, decode, encode
from common.config import DUCFConfig
from common.messages import SNAPSHOT_MAX_VEHICLES, SNAPSHOT_VEHICLE, Snapshot
from common.validation import Bounds, snapshot_problem
from common.wire_limits import wire_limits
from deploy.dashboard.feed import Feed
from deploy.watcher import classify
from tests.unit.fakes import FakeSample
from vehicle_interactor.world import DRIVER_FALLBACK, DRIVER_MODEL, DRIVER_RULE, World

RUN = "0123456789abcdef"
BOUNDS = Bounds.from_config(DUCFConfig())


def rows(n: int, position: float = 80.0, velocity: float = 10.0, lane: int = 0, driver: int = 0) -> bytes:
    r = np.zeros(n, dtype=SNAPSHOT_VEHICLE)
    r["vehicle_id"], r["lane"], r["driver"], r["position"], r["velocity"] = np.arange(n), lane, driver, position, velocity
    return r.tobytes()


def snapshot(**over) -> Snapshot:
    fields = dict(intersection="A", run_id=RUN, sim_time=10.0, episode=1, lane_length=150.0, conflict_offset=5.0, model_version=3,
                  global_version=2, collided_total=0, vehicles=rows(4))
    return Snapshot(**(fields | over))


def test_the_largest_snapshot_fits_its_wire_cap_and_one_more_vehicle_is_refused():
    limit = wire_limits()["snapshot"]
    full = encode(snapshot(vehicles=rows(SNAPSHOT_MAX_VEHICLES)))
    assert len(full) <= limit.max_bytes
    assert len(decode(full, Snapshot, limit=limit).rows()) == SNAPSHOT_MAX_VEHICLES
    over = msgpack.unpackb(encode(snapshot()), raw=False) | {"vehicles": rows(SNAPSHOT_MAX_VEHICLES + 1)}
    with pytest.raises(CodecError):
        decode(msgpack.packb(over, use_bin_type=True), Snapshot, limit=limit)


@pytest.mark.parametrize("vehicles", [rows(3)[:-1], rows(2, position=np.nan), rows(2, lane=4), rows(2, driver=3)])
def test_malformed_vehicle_records_are_refused_by_the_codec(vehicles):
    payload = msgpack.unpackb(encode(snapshot()), raw=False) | {"vehicles": vehicles}
    with pytest.raises(CodecError):
        decode(msgpack.packb(payload, use_bin_type=True), Snapshot)


@pytest.mark.parametrize("over,reason", [
    (dict(vehicles=rows(1, position=400.0)), "position_out_of_range"),
    (dict(vehicles=rows(1, position=-40.0)), "position_out_of_range"),
    (dict(vehicles=rows(1, velocity=30.0)), "velocity_out_of_range"),
    (dict(lane_length=300.0), "other_geometry"),
    (dict(sim_time=1e300), "sim_time_out_of_range"),
    (dict(collided_total=2**41), "count_out_of_range"),
])
def test_implausible_snapshots_are_refused_by_validation(over, reason):
    assert snapshot_problem(BOUNDS, snapshot()) is None
    assert snapshot_problem(BOUNDS, snapshot(**over)) == reason


def test_the_snapshot_key_is_a_viewer_link_of_its_intersection_that_no_launcher_watcher_matches():
    import zenoh

    from deploy.topology import EDGE_CLOUD, SINGLE, plan

    assert classify(keys.snapshot("B")) == ("VI->viewer", "snapshot", "B")
    assert keys.parse_snapshot_key(keys.snapshot("B")) == "B"
    for topology in (SINGLE, EDGE_CLOUD):  # a watcher there would make every interactor send snapshots unwatched
        for router in plan(topology, ["A", "B"], None).routers:
            for key in router.watch.split():
                assert not zenoh.KeyExpr(key).intersects(zenoh.KeyExpr(keys.snapshot_all())), (topology, key)


def test_the_world_says_who_drove_each_vehicle():
    cfg = DUCFConfig()
    world = World(cfg, [2100.0], seed=3, engine="numpy")
    assert world.snapshot()["lane"].size == 0
    for _ in range(200):
        world.step("rule")
    seen = world.snapshot()
    assert seen["lane"].size > 0 and (seen["driver"] == DRIVER_RULE).all()
    assert (seen["position"] <= cfg.world.lane_length).all() and (seen["position"] >= -cfg.world.conflict_offset - 2).all()
    model = lambda states: np.full(len(states), 3.0)  # noqa: E731 - full throttle: the shield must take over somewhere
    drivers = set()
    for _ in range(300):
        world.step("dagger", model, model_share=1.0)
        drivers |= set(world.snapshot()["driver"].tolist())
    assert DRIVER_MODEL in drivers and DRIVER_FALLBACK in drivers


def test_the_feed_keeps_valid_snapshots_and_counts_the_rest():
    feed = Feed(DUCFConfig())
    feed.on_sample(FakeSample(keys.snapshot("A"), encode(snapshot())))
    feed.on_sample(FakeSample(keys.snapshot("B"), encode(snapshot())))  # the key names another intersection
    feed.on_sample(FakeSample(keys.snapshot("A"), encode(snapshot(vehicles=rows(1, velocity=99.0)))))
    feed.on_sample(FakeSample(keys.snapshot("A"), b"\x00garbage"))
    state = feed.state()
    assert list(state["intersections"]) == ["A"] and len(state["intersections"]["A"]["snapshot"]["vehicles"]) == 4
    assert state["traffic"]["refusals"]["dashboard"] == {"snapshot:key_mismatch": 1, "snapshot:not_msgpack": 1,
                                                         "snapshot:velocity_out_of_range": 1}
    assert state["traffic"]["links"]["VI->viewer"]["messages"] == 4


SUITE = settings(max_examples=80, suppress_health_check=[HealthCheck.too_slow])
FIELD = st.sampled_from(["sim_time", "episode", "lane_length", "conflict_offset", "model_version", "collided_total", "vehicles",
                         "intersection", "run_id", "kind", "schema_version", "extra"])
VALUE = st.one_of(st.floats(), st.integers(min_value=-2**63, max_value=2**64 - 1), st.text(max_size=80), st.binary(max_size=2000),
                  st.none(), st.booleans())


@SUITE
@given(edits=st.lists(st.tuples(FIELD, VALUE), max_size=4), intersections=st.lists(st.sampled_from(["A", "B", "C"]), max_size=6))
def test_whatever_arrives_the_feed_keeps_only_plausible_bounded_snapshots(edits, intersections):
    feed = Feed(DUCFConfig(), max_intersections=2)
    for x in intersections or ["A"]:
        raw = msgpack.unpackb(encode(snapshot(intersection=x)), raw=False)
        for name, value in edits:
            raw[name] = value
        feed.on_sample(FakeSample(keys.snapshot(x), msgpack.packb(raw, use_bin_type=True)))
    state = feed.state()
    assert len(state["intersections"]) <= 2
    for view in state["intersections"].values():
        snap = view["snapshot"]
        if snap is None:
            continue
        assert snap["lane_length"] == 150.0 and len(snap["vehicles"]) <= SNAPSHOT_MAX_VEHICLES
        for _vid, lane, driver, _hit, position, velocity in snap["vehicles"]:
            assert 0 <= lane < 4 and driver in ("rule", "model", "fallback")
            assert -20 <= position <= 150.01 and 0 <= velocity <= 13.01
    refused = sum(state["traffic"]["refusals"]["dashboard"].values())
    kept = state["snapshots"]
    assert refused + kept == len(intersections or ["A"])


class FakePublisher:
    """A publisher whose matching status the test sets (the bus's says whether any subscriber matches)."""

    def __init__(self, matching: bool) -> None:
        self.matching = matching
        self.sent: list[bytes] = []

    def matched(self) -> bool:
        return self.matching

    def put(self, payload) -> None:
        self.sent.append(payload)


def test_the_vehicle_interactor_sends_snapshots_only_while_someone_subscribes():
    import zenoh  # noqa: F401 - the daemon module needs it

    from common.runtime import StopFlag
    from tests.unit.fakes import FakeSession
    from vehicle_interactor.daemon import VehicleInteractor

    cfg = DUCFConfig()
    vi = VehicleInteractor(cfg, FakeSession(), "A", 1500.0, StopFlag(install=False))
    world = World(cfg, [1500.0], seed=1, engine="numpy")
    for _ in range(100):
        world.step("rule")
    vi.snapshot_publisher = FakePublisher(matching=False)
    vi.publish_snapshot(world, 0)
    assert vi.snapshot_publisher.sent == [] and vi.snapshots_sent == 0
    vi.snapshot_publisher = FakePublisher(matching=True)
    vi.publish_snapshot(world, 0)
    (payload,) = vi.snapshot_publisher.sent
    msg = decode(payload, Snapshot, limit=wire_limits()["snapshot"])
    assert snapshot_problem(BOUNDS, msg) is None and msg.intersection == "A" and msg.run_id == vi.run_id
    assert sorted(msg.rows()["vehicle_id"].tolist()) == sorted(world.snapshot()["vehicle_id"].tolist())



def test_the_feed_counts_a_token_that_comes_back_as_a_restart():
    feed = Feed(DUCFConfig(), max_nodes=2)
    for up in (True, False, True, False, True):
        feed.on_alive(keys.alive("trainer", "A"), up)
    feed.on_alive(keys.alive("vehicle", "A"), True)
    feed.on_alive(keys.alive("vehicle", "B"), True)  # over max_nodes
    feed.on_alive("ducf/alive/trainer/a*b", True)
    state = feed.state()
    assert [(n["role"], n["id"], n["alive"], n["restarts"]) for n in state["nodes"]] == [("trainer", "A", True, 2),
                                                                                        ("vehicle", "A", True, 0)]
    assert state["traffic"]["refusals"]["dashboard"] == {"liveliness:bad_key": 1, "liveliness:too_many_nodes": 1}
