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

from common.codec import CodecError, RejectCounter, decode, encode, weights_to_wire, wire_to_arrays
from common.messages import (
    Clock,
    MESSAGE_TYPES, EdgeMetrics, EdgeModel, Experience, ExperienceBatch, GlobalModel, LocalUpdate,
    RoundStart, Threshold, WireWeights,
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


def experience(**over) -> Experience:
    fields = dict(intersection="x1", vehicle_id="v7", state=np.linspace(-3, 150, 24), rule_action=-1.5,
                  model_version=3, sim_time=12.3, loss=0.25)
    return Experience(**(fields | over))


RUN = "0123456789abcdef"


def samples() -> list:
    """One valid message of every kind."""
    w = small_weights()
    return [
        experience(),
        ExperienceBatch(intersection="x1", vehicle_ids=["a", "b"], states=np.zeros((2, 24)), rule_actions=[1, 2],
                        model_versions=[0, 1], sim_times=[0.1, 0.2], losses=[None, 0.5]),
        EdgeModel(intersection="x1", version=4, weights=w),
        Threshold(intersection="x1", threshold=None, model_version=0, discard_factor=0.3),
        EdgeMetrics(intersection="x1", episode=2, sim_time=120.0, vehicles=40, collided=0, collision_ratio=0.0,
                    mean_velocity=12.5, discomfort_sum=300.0, discomfort_per_step=6.2, waiting=1, generated=4000,
                    uploaded=1200, discarded=2800, bytes_sent=280000),
        RoundStart(run_id=RUN, round=0, weights=w, deadline_s=60.0, strategy="density", global_version=0),
        LocalUpdate(run_id=RUN, round=1, intersection="x2", weights=w, density=900.0, samples=4800, train_loss=0.01, steps=200),
        GlobalModel(run_id=RUN, round=1, version=2, weights=w, strategy="uniform"),
        Clock(run_id=RUN, intersection="x1", sim_time=12.5, generated=300, uploaded=280),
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
@given(state=states, action=finite, version=st.integers(0, 2**40), t=nonneg, loss=st.none() | nonneg, vid=ids)
def test_experience_round_trip(state, action, version, t, loss, vid):
    msg = Experience(intersection="x", vehicle_id=vid, state=state, rule_action=action, model_version=version,
                     sim_time=t, loss=loss)
    back = decode(encode(msg), Experience)
    assert back == msg
    np.testing.assert_array_equal(back.state_array(), np.asarray(state, np.float32))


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


def test_experience_state_travels_as_float32_bytes():
    assert raw(experience())["state"] == np.linspace(-3, 150, 24).astype("<f4").tobytes()


def test_experience_batch_arrays():
    batch = samples()[1]
    assert batch.states_array().shape == (2, 24)
    with pytest.raises(ValueError, match="must all have 2 entries"):
        ExperienceBatch(intersection="x1", vehicle_ids=["a", "b"], states=np.zeros((1, 24)), rule_actions=[1, 2],
                        model_versions=[0, 1], sim_times=[0.1, 0.2], losses=[None, 0.5])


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
    message = rf"experience: unsupported schema_version {re.escape(repr(version))} \(expected 2\)"
    with pytest.raises(CodecError, match=message):
        decode(edited(experience(), ("schema_version",), version), Experience)


def test_rejects_unknown_and_unexpected_kind():
    with pytest.raises(CodecError, match="unknown message kind 'nope'"):
        decode(edited(experience(), ("kind",), "nope"), Experience)
    with pytest.raises(CodecError, match="unknown message kind None"):
        decode(pack({"schema_version": 1}), Experience)
    with pytest.raises(CodecError, match=r"unexpected message kind 'experience' \(expected edge_model\)"):
        decode(encode(experience()), EdgeModel)


def test_rejects_garbage_and_non_maps():
    with pytest.raises(CodecError, match="not valid msgpack"):
        decode(b"\xc1\xff\x00garbage", Experience)
    with pytest.raises(CodecError, match="not valid msgpack"):
        decode(encode(experience()) + b"\x00", Experience)  # trailing bytes
    with pytest.raises(CodecError, match=r"not a msgpack map \(got tuple\)"):
        decode(pack([1, 2, 3]), Experience)
    with pytest.raises(CodecError, match="payload must be bytes"):
        decode("text", Experience)


def test_rejects_oversized_payload():
    payload = encode(samples()[2])
    with pytest.raises(CodecError, match=rf"payload of {len(payload)} bytes exceeds the limit of 100 bytes"):
        decode(payload, EdgeModel, max_bytes=100)


def model_edit(path: tuple, value) -> bytes:
    return edited(samples()[2], ("weights",) + path, value)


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


@pytest.mark.parametrize("bad", [math.nan, math.inf])
def test_rejects_non_finite_state_on_the_wire(bad):
    state = np.zeros(24, "<f4")
    state[5] = bad
    with pytest.raises(CodecError, match="invalid experience: state: Value error, state contains NaN or inf"):
        decode(edited(experience(), ("state",), state.tobytes()), Experience)


@pytest.mark.parametrize("bad", [math.nan, -math.inf, 1e39])  # 1e39 overflows float32
def test_rejects_non_finite_state_at_construction(bad):
    with pytest.raises(ValueError, match="state contains NaN or inf"):
        experience(state=[0.0] * 23 + [bad])


def test_rejects_non_finite_floats_and_bad_fields():
    with pytest.raises(CodecError, match="invalid experience: rule_action: Input should be a finite number"):
        decode(edited(experience(), ("rule_action",), math.nan), Experience)
    with pytest.raises(CodecError, match="state must have 24 values"):
        decode(edited(experience(), ("state",), b"\0" * 92), Experience)
    with pytest.raises(CodecError, match="vehicle_id: Value error, vehicle id must be a non-empty string"):
        decode(edited(experience(), ("vehicle_id",), "a/b"), Experience)
    with pytest.raises(CodecError, match="model_version: Input should be a valid integer"):
        decode(edited(experience(), ("model_version",), "3"), Experience)  # strict: no string coercion
    with pytest.raises(CodecError, match="Extra inputs are not permitted"):
        decode(edited(experience(), ("extra",), 1), Experience)
    with pytest.raises(CodecError, match=r"invalid local_update: density: Input should be greater than 0"):
        decode(edited(samples()[6], ("density",), 0.0), LocalUpdate)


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
    good = encode(experience())
    with caplog.at_level(logging.WARNING, logger="common.codec"):
        assert counter.decode(good, Experience, "experience") == experience()
        assert counter.decode(b"junk", Experience, "experience") is None
        assert counter.decode(encode(samples()[2]), Experience, "experience") is None
    assert counter.snapshot() == {"experience:not_msgpack": 1, "experience:wrong_kind": 1}
    assert counter.total() == 2
    assert len(caplog.records) == 2 and "refused experience message: not_msgpack (payload is not valid msgpack" in caplog.text
    with caplog.at_level(logging.WARNING, logger="common.codec"):
        counter.decode(b"more junk", Experience, "experience")  # same reason again: counted, not logged
        counter.refuse("experience", "state_out_of_range")
    assert counter.snapshot()["experience:not_msgpack"] == 2 and len(caplog.records) == 3
