"""Limits before decoding: sizes, msgpack bombs, long ids, key chunks and forged versions are refused and
counted before they cost memory or reach state (issue: one message must not stop learning)."""

from __future__ import annotations

import json
import resource
import tempfile
from pathlib import Path

import json5
import msgpack
import pytest
import zenoh

from cloud_aggregator.daemon import CloudAggregator
from common.codec import CodecError, RejectCounter, decode, encode, weights_to_wire
from common.config import load_config
from common.messages import Clock, ExperienceBatch, GlobalModel, RoundStart
from common.policy import initial_arrays
from common.runtime import StopFlag
from common.wire_limits import TRANSPORT_MAX_MESSAGE_SIZE, limits_from_config, wire_limits
from common.zenoh_session import make_config, router_config
from deploy import secure_profile
from edge_trainer.daemon import EdgeTrainer
from tests.unit.fakes import FakeSample, FakeSession, LengthOnlyPayload
from tests.unit.test_trainer_rounds import trainer_in_run
from vehicle_interactor.daemon import VehicleInteractor

ROOT = Path(__file__).resolve().parents[2]
RUN = "0123456789abcdef"
LIMITS = wire_limits()


def config(tmp_path):
    tmp = Path(tempfile.mkdtemp(dir=tmp_path))
    return load_config(None, [f"store.path={tmp / 'store'}", f"federation.checkpoint_dir={tmp / 'ckpt'}"])


def global_model(version: int, round_: int) -> GlobalModel:
    return GlobalModel(run_id=RUN, round=round_, version=version, weights=weights_to_wire(initial_arrays(3)), strategy="density")


def test_every_kind_has_a_cap_above_its_largest_legitimate_message():
    gm = encode(global_model(1, 0))
    assert len(gm) < LIMITS["global_model"].max_bytes < 3 * len(gm)
    assert decode(gm, GlobalModel, limit=LIMITS["global_model"]).version == 1
    clock = encode(Clock(run_id=RUN, intersection="A" * 64, sim_time=1.0, generated=10**9, uploaded=10**9))
    assert decode(clock, Clock, limit=LIMITS["clock"]).intersection == "A" * 64
    assert max(limit.max_bytes for limit in LIMITS.values()) < TRANSPORT_MAX_MESSAGE_SIZE


@pytest.mark.parametrize("kind,cls", [("global_model", GlobalModel), ("clock", Clock), ("experience_batch", ExperienceBatch)])
def test_an_oversized_payload_is_refused_before_it_is_copied(kind, cls):
    rejects = RejectCounter(limits=LIMITS)
    assert rejects.decode(LengthOnlyPayload(LIMITS[kind].max_bytes + 1), cls, kind) is None
    assert rejects.snapshot() == {f"{kind}:oversize": 1}


def test_a_msgpack_bomb_is_refused_while_it_is_read_with_bounded_memory():
    bomb = msgpack.packb({str(i): None for i in range(1_000_000)})  # 6.9 MB: a million map entries
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    for kind, cls in (("clock", Clock), ("global_model", GlobalModel), ("experience_batch", ExperienceBatch)):
        limit = LIMITS[kind]
        with pytest.raises(CodecError) as err:
            decode(bomb, cls, limit=limit.__class__(max_bytes=len(bomb) + 1, max_map_len=limit.max_map_len))
        assert err.value.reason == "too_many_items"
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 100, f"refusing the bomb grew the peak RSS by {grown_mb:.0f} MB"
    strings = msgpack.packb({"kind": "clock", "run_id": "x" * 100_000})
    with pytest.raises(CodecError) as err:
        decode(strings, Clock, limit=LIMITS["clock"].__class__(max_bytes=10**6))
    assert err.value.reason == "too_many_items"


def test_long_ids_are_refused_in_messages_and_on_keys(tmp_path):
    batch = msgpack.packb({"schema_version": 2, "kind": "experience_batch", "intersection": "A",
                           "vehicle_ids": ["v" * 65], "records": b"\0" * 118})
    with pytest.raises(CodecError):
        decode(batch, ExperienceBatch, limit=LIMITS["experience_batch"])
    trainer = EdgeTrainer(config(tmp_path), FakeSession(), "A", 300.0, StopFlag(install=False))
    try:
        trainer.on_experience(FakeSample("ducf/edge/A/vehicle/" + "v" * 60_000 + "/experience", b"\0" * 118))
        trainer.on_experience(FakeSample("ducf/edge/A/vehicle/v1/experience", b"\xc1" * 10_000))
        assert trainer.rejects.snapshot() == {"experience:key_mismatch": 1, "experience:oversize": 1}
        assert not trainer.inbox_vehicles
    finally:
        trainer.store.close()


def test_key_chunks_that_are_no_id_are_counted_by_the_aggregator(tmp_path):
    ca = CloudAggregator(config(tmp_path), FakeSession(), StopFlag(install=False))

    ca.on_update(FakeSample("ducf/cloud/update/a.b", b"x"))
    ca.on_alive("ducf/alive/trainer/" + "t" * 100, True)
    assert ca.rejects.snapshot() == {"alive:bad_key": 1, "local_update:bad_key": 1}
    assert not ca.core.trainers.alive


def test_a_version_2_40_global_model_cannot_stop_learning_on_the_road(tmp_path):
    """An idle trainer between rounds: the forged version is refused, the next honest one adopted."""
    cfg = config(tmp_path)
    trainer = EdgeTrainer(cfg, FakeSession(), "A", 300.0, StopFlag(install=False))
    try:
        trainer_in_run(trainer, RUN, 0)
        trainer.on_global(encode(global_model(2**40, 0)))
        trainer.maybe_adopt_global()
        assert trainer.rounds.global_version == 0 and trainer.rejects.snapshot() == {"global_model:version_ahead_of_round": 1}
        trainer.on_global(encode(global_model(1, 0)))
        trainer.maybe_adopt_global()
        assert trainer.rounds.global_version == 1
        forged_round = RoundStart(run_id=RUN, round=1, weights=weights_to_wire(initial_arrays(3)), deadline_s=60.0,
                                  strategy="density", global_version=2**40)
        trainer.on_round(encode(forged_round))
        assert trainer.rounds.pending_round is None and trainer.rejects.snapshot()["round_start:version_ahead_of_round"] == 1
    finally:
        trainer.store.close()
    vehicle = VehicleInteractor(cfg, FakeSession(), "A", 300.0, StopFlag(install=False))
    vehicle.on_global(encode(global_model(2**40, 0)))
    assert vehicle.global_version == 0 and vehicle.rejects.snapshot() == {"global_model:version_ahead_of_round": 1}


def test_daemons_decode_with_the_configured_limits(tmp_path):
    cfg = load_config(None, ["learning.hidden=128", "limits.max_batch_vehicles=50"])
    limits = limits_from_config(cfg)
    assert limits["global_model"].max_bytes > wire_limits(64)["global_model"].max_bytes
    assert limits["experience_batch"].max_array_len == 50


def test_every_zenoh_config_ducf_writes_or_ships_caps_the_message_size():
    params = load_config().zenoh
    for conf in (make_config(params), router_config(["tcp/127.0.0.1:7447"])):
        assert json.loads(conf.get_json("transport/link/rx/max_message_size")) == TRANSPORT_MAX_MESSAGE_SIZE
    plain = json5.loads((ROOT / "deploy" / "zenohd.json5").read_text())
    secure = json5.loads((ROOT / "deploy" / "zenohd-secure.json5").read_text())
    for shipped in (plain, secure):
        assert shipped["transport"]["link"]["rx"]["max_message_size"] == TRANSPORT_MAX_MESSAGE_SIZE
    assert secure == json5.loads(secure_profile.compose_secure_router_text())
