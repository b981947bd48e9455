"""Signed round starts, models and updates: who may have sent them is checked against provisioned keys."""

from __future__ import annotations

import os
import stat

import pytest

from cloud_aggregator.daemon import CloudAggregator
from common import keys
from common.codec import decode, encode, weights_to_wire
from common.config import load_config
from common.messages import EdgeModel, GlobalModel, LocalUpdate, RoundStart
from common.policy import initial_arrays
from common.runtime import StopFlag
from common.signing import TrustedKeys, init_key_set, load_signing_key, sign
from edge_trainer.daemon import EdgeTrainer
from tests.unit.fakes import FakeSample, FakeSession
from tests.unit.test_trainer_rounds import trainer_in_run
from vehicle_interactor.daemon import VehicleInteractor

RUN = "0123456789abcdef"


@pytest.fixture()
def key_set(tmp_path):
    files = init_key_set(tmp_path / "keys", ["A", "B"])
    return {identity: load_signing_key(path) for identity, path in files.items()}, tmp_path / "keys" / "public.json"


def weights(seed: int = 1):
    return weights_to_wire(initial_arrays(seed))


def global_model(version=1, round_=0, seed=1) -> GlobalModel:
    return GlobalModel(run_id=RUN, round=round_, version=version, weights=weights(seed), strategy="density")


def cfg_for(tmp_path, public, signing_key=None):
    sets = [f"store.path={tmp_path / 'store'}", f"federation.checkpoint_dir={tmp_path / 'ckpt'}",
            f"security.trusted_keys={public}"]
    return load_config(None, sets + ([f"security.signing_key={signing_key}"] if signing_key else []))


def test_a_signature_binds_every_field_and_its_signer(key_set):
    signing, public = key_set
    trusted = TrustedKeys.load(public)
    good = sign(global_model(), signing["aggregator"])
    assert trusted.problem(good) is None
    assert trusted.problem(global_model()) == "unsigned"
    assert trusted.problem(good.model_copy(update={"version": 2})) == "bad_signature"
    assert trusted.problem(good.model_copy(update={"weights": weights(2)})) == "bad_signature"
    assert trusted.problem(sign(global_model(), signing["trainer-A"])) == "bad_signature"  # a trainer is no aggregator
    update = LocalUpdate(run_id=RUN, round=0, intersection="A", weights=weights(), density=300.0, samples=10, train_loss=0.1, steps=1)
    assert trusted.problem(sign(update, signing["trainer-A"])) is None
    assert trusted.problem(sign(update, signing["trainer-B"])) == "bad_signature"  # B cannot speak for A
    z = update.model_copy(update={"intersection": "Z"})
    assert trusted.problem(sign(z, signing["trainer-A"])) == "unknown_signer"


def test_key_files_are_private_and_kept_when_the_set_grows(tmp_path):
    first = init_key_set(tmp_path / "k", ["A"])
    before = (tmp_path / "k" / "trainer-A.key").read_text()
    second = init_key_set(tmp_path / "k", ["A", "B"])
    assert (tmp_path / "k" / "trainer-A.key").read_text() == before and set(second) == {"aggregator", "trainer-A", "trainer-B"}
    for path in second.values():
        assert stat.S_IMODE(os.stat(path).st_mode) == 0o600
    assert stat.S_IMODE(os.stat(tmp_path / "k").st_mode) == 0o700
    assert first["aggregator"] == second["aggregator"]
    with pytest.raises(ValueError, match="cannot read trusted keys"):
        TrustedKeys.load(tmp_path / "nope.json")


def test_receivers_refuse_unsigned_and_wrongly_signed_and_replayed_messages(tmp_path, key_set):
    signing, public = key_set
    trainer = EdgeTrainer(cfg_for(tmp_path, public), FakeSession(), "A", 300.0, StopFlag(install=False))
    try:
        trainer_in_run(trainer, RUN, 0)
        trainer.on_global(encode(global_model(version=1)))  # unsigned
        trainer.on_global(encode(sign(global_model(version=1), signing["trainer-A"])))  # the wrong signer
        forged = sign(global_model(version=1), signing["aggregator"]).model_copy(update={"weights": weights(7)})
        trainer.on_global(encode(forged))  # a valid signature over other weights
        trainer.maybe_adopt_global()
        assert trainer.rounds.global_version == 0
        trainer.on_global(encode(sign(global_model(version=1), signing["aggregator"])))
        trainer.maybe_adopt_global()
        assert trainer.rounds.global_version == 1
        trainer.on_global(encode(sign(global_model(version=2, round_=1), signing["aggregator"])))
        trainer.maybe_adopt_global()
        trainer.on_global(encode(sign(global_model(version=1), signing["aggregator"])))  # replayed, signed and all
        assert trainer.rounds.global_version == 2
        rs = RoundStart(run_id=RUN, round=1, weights=weights(), deadline_s=60.0, strategy="density", global_version=1)
        trainer.on_round(encode(rs))
        assert trainer.rounds.pending_round is None
        trainer.on_round(encode(sign(rs, signing["aggregator"])))
        assert trainer.rounds.pending_round is not None
        assert trainer.rejects.snapshot() == {"global_model:unsigned": 1, "global_model:bad_signature": 2,
                                              "global_model:older_version": 1, "round_start:unsigned": 1}
    finally:
        trainer.store.close()

    vehicle = VehicleInteractor(cfg_for(tmp_path, public), FakeSession(), "A", 300.0, StopFlag(install=False))
    model = EdgeModel(intersection="A", version=1, global_version=0, weights=weights())
    vehicle.on_model(encode(model))
    vehicle.on_model(encode(sign(model, signing["trainer-B"])))
    assert vehicle.model_source is None
    vehicle.on_model(encode(sign(model, signing["trainer-A"])))
    assert vehicle.model_source == "edge"
    assert vehicle.rejects.snapshot() == {"edge_model:unsigned": 1, "edge_model:bad_signature": 1}

    ca = CloudAggregator(cfg_for(tmp_path, public, signing_key=tmp_path / "keys" / "aggregator.key"), FakeSession(),
                         StopFlag(install=False))
    update = LocalUpdate(run_id=ca.core.run_id, round=0, intersection="A", weights=weights(), density=300.0, samples=10,
                         train_loss=0.1, steps=1)
    ca.on_alive(keys.alive(keys.ROLE_ET, "A"), True)
    (put_round, _), trusted = ca.core.tick(0.0), TrustedKeys.load(public)  # round 0 opens, expecting A
    ca.on_update(FakeSample(keys.cloud_update("A"), encode(update)))
    ca.on_update(FakeSample(keys.cloud_update("A"), encode(sign(update, signing["trainer-B"]))))
    assert not ca.core.open_round.results
    ca.on_update(FakeSample(keys.cloud_update("A"), encode(sign(update, signing["trainer-A"]))))
    assert set(ca.core.open_round.results) == {"A"}
    assert ca.rejects.snapshot() == {"local_update:unsigned": 1, "local_update:bad_signature": 1}
    # what the aggregator sends is signed with its key: the round start, and the model its queryable answers
    assert trusted.problem(decode(put_round.payload, RoundStart)) is None
    assert trusted.problem(decode(ca.core.answer_model(), GlobalModel)) is None
