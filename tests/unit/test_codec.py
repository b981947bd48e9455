"""Codec round trips for every message kind, and every refusal with its message."""

from __future__ import annotations

import logging
import math
import re

import msgpack
import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st
from hypothesis.extra import numpy as hnp

from common.codec import CodecError, RejectCounter, decode, decode_experiences, encode, weights_to_wire, wire_to_arrays
from common.messages import (
    EXPERIENCE_RECORD, MESSAGE_TYPES, SNAPSHOT_VEHICLE, Snapshot, Clock, EdgeMetrics, EdgeModel, ExperienceBatch, GlobalModel, LocalUpdate,
    RoundStart, Threshold, WireWeights, experience_records,
)

f32 = st.floats(width=32, allow_nan=False, allow_infinity=False)
finite = st.floats(allow_nan=False, allow_infinity=False, min_value=-1e9, max_value=1e9)
nonneg = st.floats(min_value=0, max_value=1e9)
ids = st.from_regex(r"\A[A-Za-z0-9_-]{1,12}\Z")
states = st.lists(f32, min_size=24, max_size=24)
weight_sets = st.dictionaries(
    st.text(min_size=1, max_size=10),
    hnp.arrays(np.float32, hnp.array_shapes(min_dims=1, max_dims=3, min_side=0, max_side=5), elements=f32),
    min_size=1, max_size=4,
)


def small_weights() -> WireWeights:
    return weights_to_wire({"a": np.arange(6, dtype=np.float32).reshape(2, 3), "b": np.ones(2, np.float32)})


def clock(**over) -> Clock:
    """The msgpack message the generic codec tests edit (str, float and int fields)."""
    fields = dict(run_id=RUN, intersection="x1", sim_time=12.5, generated=300, uploaded=280)
    return Clock(**(fields | over))


RUN = "0123456789abcdef"


def samples() -> list:
    """One valid message of every kind."""
    w = small_weights()
    return [
        ExperienceBatch(intersection="x1", vehicle_ids=["a", "b"],
                        records=experience_records(np.zeros((2, 24)), [1, 2], [np.nan, 0.5], 0.2, 1).tobytes()),
        EdgeModel(intersection="x1", version=4, weights=w),
        Threshold(intersection="x1", threshold=None, model_version=0),
        EdgeMetrics(intersection="x1", episode=2, sim_time=120.0, vehicles=40, collided=0, collision_ratio=0.0,
                    mean_velocity=12.5, discomfort_sum=300.0, discomfort_per_step=6.2, waiting=1, generated=4000,
                    uploaded=1200, discarded=2800, bytes_sent=280000),
        RoundStart(run_id=RUN, round=0, weights=w, deadline_s=60.0, strategy="density", global_version=0),
        LocalUpdate(run_id=RUN, round=1, intersection="x2", weights=w, density=900.0, samples=4800, train_loss=0.01, steps=200),
        GlobalModel(run_id=RUN, round=1, version=2, weights=w, strategy="uniform"),
        Clock(run_id=RUN, intersection="x1", sim_time=12.5, generated=300, uploaded=280),
        Snapshot(intersection="x1", run_id=RUN, sim_time=3.0, episode=0, lane_length=150.0, conflict_offset=5.0, model_version=2,
                 global_version=1, collided_total=0, vehicles=np.zeros(3, dtype=SNAPSHOT_VEHICLE).tobytes()),
    ]


def raw(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def pack(obj) -> bytes:
    return msgpack.packb(obj, use_bin_type=True)


def test_samples_cover_every_kind():
    assert {type(m) for m in samples()} == set(MESSAGE_TYPES.values())


@pytest.mark.parametrize("msg", samples(), ids=lambda m: m.kind)
def test_round_trip_every_kind(msg):
    assert decode(encode(msg), type(msg)) == msg
    assert decode(encode(msg), tuple(MESSAGE_TYPES.values())) == msg


@settings(max_examples=50, deadline=None)
@given(state=states, action=f32, version=st.integers(0, 2**32 - 1), t=nonneg, loss=st.none() | f32)
def test_experience_record_round_trip(state, action, version, t, loss):
    records = experience_records(state, [action], None if loss is None else [loss], t, version)
    back = decode_experiences(records.tobytes())
    assert len(back) == 1 and back["model_version"][0] == version and back["sim_time"][0] == t
    np.testing.assert_array_equal(back["values"][0, :24], np.asarray(state, np.float32))
    assert back["values"][0, 24] == np.float32(action)
    assert np.isnan(back["values"][0, 25]) if loss is None else back["values"][0, 25] == np.float32(loss)


@settings(max_examples=50, deadline=None)
@given(arrays=weight_sets)
def test_weights_round_trip_exact(arrays):
    wire = weights_to_wire(arrays)
    msg = decode(encode(EdgeModel(intersection="x", version=1, weights=wire)), EdgeModel)
    back = wire_to_arrays(msg.weights, {n: a.shape for n, a in arrays.items()})
    assert back.keys() == arrays.keys()
    for name, array in arrays.items():
        assert back[name].dtype == np.float32 and back[name].flags.writeable
        np.testing.assert_array_equal(back[name], array)


def test_experience_record_is_lean():
    content = 26 * 4  # 24 state values, the rule's action and the loss as float32
    assert EXPERIENCE_RECORD.itemsize == 118 and EXPERIENCE_RECORD.itemsize <= 1.3 * content


def test_experience_forms_are_versioned_and_refused_clearly():
    good = experience_records(np.zeros(24), [0.5], None, 1.0, 0).tobytes()
    old = pack({"schema_version": 1, "kind": "experience", "state": b"\0" * 96})  # what schema-1 vehicles sent
    with pytest.raises(CodecError, match="msgpack map: the sender speaks experience schema 1") as err:
        decode_experiences(old)
    assert err.value.reason == "wire_form"
    with pytest.raises(CodecError, match="not a whole number of 118-byte records"):
        decode_experiences(good[:-1])
    with pytest.raises(CodecError, match="version is not 1") as err:
        decode_experiences(good[:1] + b"\x07" + good[2:])
    assert err.value.reason == "wire_version"
    with pytest.raises(CodecError, match="marker is not 0xc1") as err:
        decode_experiences(b"\x00" + good[1:])
    assert err.value.reason == "wire_version"
    # the state layout rides in the version byte: a trainer of the other layout refuses clearly
    reservation = experience_records(np.zeros(24), [0.5], None, 1.0, 0, "reservation").tobytes()
    with pytest.raises(CodecError, match="'reservation' layout, this trainer's are 'paper'") as err:
        decode_experiences(reservation)
    assert err.value.reason == "other_state_features"
    assert len(decode_experiences(reservation, "reservation")) == 1
    with pytest.raises(CodecError, match="'paper' layout"):
        decode_experiences(good, "reservation")
    with pytest.raises(CodecError, match="not valid msgpack"):
        decode(good, Clock)  # and a msgpack receiver refuses the binary form
    assert len(decode_experiences(good * 3)) == 3


def test_experience_batch_lengths():
    assert len(decode_experiences(samples()[0].records)) == 2
    with pytest.raises(ValueError, match="records hold 118 bytes, 2 vehicles need 236"):
        ExperienceBatch(intersection="x1", vehicle_ids=["a", "b"], records=b"\0" * 118)


def edited(msg, path: tuple, value) -> bytes:
    """The encoding of ``msg`` with one (nested) field replaced."""
    obj = raw(msg)
    target = obj
    for key in path[:-1]:
        target = target[key]
    target[path[-1]] = value
    return pack(obj)


@pytest.mark.parametrize("version", [1, 3, 0, True, 2.0, "2", None])
def test_rejects_wrong_schema_version(version):
    message = rf"clock: unsupported schema_version {re.escape(repr(version))} \(expected 2\)"
    with pytest.raises(CodecError, match=message):
        decode(edited(clock(), ("schema_version",), version), Clock)


def test_rejects_unknown_and_unexpected_kind():
    with pytest.raises(CodecError, match="unknown message kind 'nope'"):
        decode(edited(clock(), ("kind",), "nope"), Clock)
    with pytest.raises(CodecError, match="unknown message kind None"):
        decode(pack({"schema_version": 1}), Clock)
    with pytest.raises(CodecError, match=r"unexpected message kind 'clock' \(expected edge_model\)"):
        decode(encode(clock()), EdgeModel)


def test_rejects_garbage_and_non_maps():
    with pytest.raises(CodecError, match="not valid msgpack"):
        decode(b"\xc1\xff\x00garbage", Clock)
    with pytest.raises(CodecError, match="not valid msgpack"):
        decode(encode(clock()) + b"\x00", Clock)  # trailing bytes
    with pytest.raises(CodecError, match=r"not a msgpack map \(got tuple\)"):
        decode(pack([1, 2, 3]), Clock)
    with pytest.raises(CodecError, match="payload must be bytes"):
        decode("text", Clock)


def test_rejects_oversized_payload():
    payload = encode(samples()[1])
    with pytest.raises(CodecError, match=rf"payload of {len(payload)} bytes exceeds the limit of 100 bytes"):
        decode(payload, EdgeModel, max_bytes=100)


def model_edit(path: tuple, value) -> bytes:
    return edited(samples()[1], ("weights",) + path, value)


def test_rejects_bad_checksum():
    with pytest.raises(CodecError, match="invalid edge_model: weights: Value error, weight checksum mismatch"):
        decode(model_edit(("checksum",), "0" * 64), EdgeModel)
    data = bytearray(np.ones(2, "<f4").tobytes())
    data[0] ^= 1  # one flipped bit, shape and finiteness intact
    with pytest.raises(CodecError, match="weight checksum mismatch"):
        decode(model_edit(("tensors", "b", "data"), bytes(data)), EdgeModel)


def test_rejects_wrong_dtype_and_length():
    with pytest.raises(CodecError, match=r"weights.tensors.a: Value error, weight dtype 'float64' is not supported"):
        decode(model_edit(("tensors", "a", "dtype"), "float64"), EdgeModel)
    with pytest.raises(CodecError, match=r"weight data has 24 bytes, shape \[3, 3\] needs 36"):
        decode(model_edit(("tensors", "a", "shape"), [3, 3]), EdgeModel)
    with pytest.raises(CodecError, match="weights.tensors.a.data: Input should be a valid bytes"):
        decode(model_edit(("tensors", "a", "data"), "not bytes"), EdgeModel)


@pytest.mark.parametrize("bad", [math.nan, math.inf, -math.inf])
def test_rejects_non_finite_weights(bad):
    with pytest.raises(CodecError, match="weights contain NaN or inf"):
        decode(model_edit(("tensors", "b", "data"), np.array([1, bad], "<f4").tobytes()), EdgeModel)
    with pytest.raises(CodecError, match="cannot send weights: .*weights contain NaN or inf"):
        weights_to_wire({"w": np.array([bad])})


def test_rejects_non_finite_floats_and_bad_fields():
    with pytest.raises(CodecError, match="invalid clock: sim_time: Input should be a finite number"):
        decode(edited(clock(), ("sim_time",), math.nan), Clock)
    with pytest.raises(CodecError, match="intersection: Value error, intersection id must be 1 to 64 letters"):
        decode(edited(clock(), ("intersection",), "a/b"), Clock)
    with pytest.raises(CodecError, match="generated: Input should be a valid integer"):
        decode(edited(clock(), ("generated",), "3"), Clock)  # strict: no string coercion
    with pytest.raises(CodecError, match="run_id: String should match pattern"):
        decode(edited(clock(), ("run_id",), "XYZ"), Clock)
    with pytest.raises(CodecError, match="Extra inputs are not permitted"):
        decode(edited(clock(), ("extra",), 1), Clock)
    with pytest.raises(CodecError, match=r"invalid local_update: density: Input should be greater than 0"):
        decode(edited(samples()[5], ("density",), 0.0), LocalUpdate)


def test_wire_to_arrays_checks_names_and_shapes():
    wire = small_weights()
    with pytest.raises(CodecError, match=r"weight 'a' has shape \(2, 3\), expected \(3, 2\)"):
        wire_to_arrays(wire, {"a": (3, 2), "b": (2,)})
    with pytest.raises(CodecError, match=r"missing \['c'\], unexpected \['b'\]"):
        wire_to_arrays(wire, {"a": (2, 3), "c": (2,)})


def test_encode_refuses_non_messages():
    with pytest.raises(CodecError, match="not a DUCF message"):
        encode({"kind": "experience"})


def test_reject_counter_counts_and_logs_once(caplog):
    counter = RejectCounter()
    good = encode(clock())
    with caplog.at_level(logging.WARNING, logger="common.codec"):
        assert counter.decode(good, Clock, "experience") == clock()
        assert counter.decode(b"junk", Clock, "experience") is None
        assert counter.decode(encode(samples()[1]), Clock, "experience") is None
    assert counter.snapshot() == {"experience:not_msgpack": 1, "experience:wrong_kind": 1}
    assert counter.total() == 2
    assert len(caplog.records) == 2 and "refused experience message: not_msgpack (payload is not valid msgpack" in caplog.text
    with caplog.at_level(logging.WARNING, logger="common.codec"):
        counter.decode(b"more junk", Clock, "experience")  # same reason again: counted, not logged
        counter.refuse("experience", "state_out_of_range")
    assert counter.snapshot()["experience:not_msgpack"] == 2 and len(caplog.records) == 3
