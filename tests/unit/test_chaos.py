"""`ducf chaos`: the mutations of live payloads and the Byzantine trainer's answers."""

from __future__ import annotations

import random

import numpy as np
import pytest

from common import keys
from common.codec import CodecError, decode, decode_experiences, encode, weights_to_wire, wire_to_arrays
from common.messages import Clock, LocalUpdate, RoundStart, experience_records
from common.policy import initial_arrays
from deploy.chaos import PoisonedTrainer, extreme_copy, garbage_copy
from tests.unit.fakes import FakeSession

RUN = "0123456789abcdef"


def test_extreme_copies_still_decode_and_garbage_does_not():
    rng = random.Random(3)
    clock = encode(Clock(run_id=RUN, intersection="A", sim_time=5.0, generated=10, uploaded=9))
    record = experience_records(np.ones(24), [0.5], None, 1.0, 0).tobytes()
    passed_schema = 0
    for _ in range(50):
        copy = extreme_copy(clock, rng)
        try:  # a well-formed map of the same kind; negative extremes fail the schema, the rest pass it
            passed_schema += decode(copy, Clock) != decode(clock, Clock)
        except CodecError as exc:
            assert exc.reason == "schema", exc
        assert len(decode_experiences(extreme_copy(record, rng))) == 1
        bad = garbage_copy(clock, rng)
        if bad != clock:
            try:
                decode(bad, Clock)
            except CodecError:
                continue
            # one flipped bit inside a number can still decode: that copy is the semantic checks' business
            assert len(bad) == len(clock) and sum(a != b for a, b in zip(bad, clock)) == 1
    assert passed_schema > 15  # valid-looking messages with absurd values: the semantic checks' business


@pytest.mark.parametrize("kind, factor", [("sign_flip", -1.0), ("scale100", 100.0), ("density_lie", 1.0)])
def test_poisoned_trainer_answers_each_round_once(kind, factor):
    session = FakeSession()
    trainer = PoisonedTrainer(session, "Z", kind, 10_000.0)
    arrays = initial_arrays(0)
    start = encode(RoundStart(run_id=RUN, round=2, weights=weights_to_wire(arrays), deadline_s=60.0, strategy="density",
                              global_version=2))
    trainer.answer(start)
    trainer.answer(start)  # a repeat of the same round gets no second update
    trainer.answer(b"garbage")
    assert [key for key, _ in session.puts] == [keys.cloud_update("Z")]
    update = decode(session.puts[0][1], LocalUpdate)
    assert (update.run_id, update.round, update.intersection, update.density) == (RUN, 2, "Z", 10_000.0)
    got = wire_to_arrays(update.weights)
    assert all(np.allclose(got[n], arrays[n] * factor) for n in arrays)
    with pytest.raises(ValueError, match="unknown poison"):
        PoisonedTrainer(session, "Z", "melt", 1.0)


def test_every_limit_attack_is_refused_by_its_receiver(tmp_path):
    """Each attack on the limits before decoding, made from live payloads, is refused with its reason."""
    from common.config import load_config
    from common.messages import GlobalModel
    from common.runtime import StopFlag
    from common.wire_limits import wire_limits
    from deploy.chaos import LIMIT_ATTACKS, limit_attack
    from edge_trainer.daemon import EdgeTrainer
    from tests.unit.fakes import FakeSample
    from tests.unit.test_trainer_rounds import trainer_in_run

    limits = wire_limits()
    old = encode(GlobalModel(run_id=RUN, round=0, version=1, weights=weights_to_wire(initial_arrays(1)), strategy="density"))
    live = encode(GlobalModel(run_id=RUN, round=1, version=2, weights=weights_to_wire(initial_arrays(2)), strategy="density"))
    reasons: dict[str, set[str]] = {}
    cfg = load_config(None, [f"store.path={tmp_path / 'store'}"])
    trainer = EdgeTrainer(cfg, FakeSession(), "A", 300.0, StopFlag(install=False))
    trainer_in_run(trainer, RUN, 1, global_version=2)
    try:
        rng = random.Random(5)
        for _ in range(200):
            made = limit_attack(keys.cloud_model(), live, rng, old)
            if made is None:
                continue
            key, data, attack = made
            before = trainer.rejects.snapshot()
            trainer.on_global(FakeSample(key, data).payload)
            trainer.maybe_adopt_global()
            after = trainer.rejects.snapshot()
            new = {k for k in after if after[k] != before.get(k, 0)}
            if attack not in ("replayed_model", "forged_model"):
                assert new, f"{attack} was neither refused nor counted"
            # a replay is older than what the trainer holds, a forged copy no newer: neither is adopted (a forged
            # copy claiming a newer version would be, within the round-step rule: the ACL stops that, not this)
            reasons.setdefault(attack, set()).update(new)
            assert trainer.rounds.global_version == 2, f"{attack} was adopted"
        experience = experience_records(np.ones(24), [0.5], None, 1.0, 0).tobytes()
        key, data, attack = next(m for m in (limit_attack(keys.experience("A", "v1"), experience, random.Random(i))
                                             for i in range(100)) if m and m[2] == "long_id")
        trainer.on_experience(FakeSample(key, data))
        assert trainer.rejects.snapshot()["experience:key_mismatch"] == 1
    finally:
        trainer.store.close()
    assert set(reasons) == set(LIMIT_ATTACKS) - {"long_id"} | ({"long_id"} if "long_id" in reasons else set())
    assert reasons["oversize"] == {"global_model:oversize"} and reasons["bomb"] == {"global_model:too_many_items"}
    assert reasons["huge_version"] == {"global_model:version_ahead_of_round"}
    assert len(limit_attack(keys.cloud_model(), live, random.Random(0), old)[1]) < limits["experience_batch"].max_bytes * 2


@pytest.mark.parametrize("endpoint,local", [("tcp/127.0.0.1:7447", True), ("tls/localhost:7447", True), ("tcp/[::1]:7447", True),
                                            ("tcp/127.3.4.5:1", True), ("tcp/10.0.0.1:7447", False), ("tcp/example.org:7447", False)])
def test_loopback_endpoints(endpoint, local):
    from deploy.chaos import is_loopback_endpoint

    assert is_loopback_endpoint(endpoint) is local


def test_chaos_refuses_a_remote_router_and_options_past_its_caps():
    from typer.testing import CliRunner

    from deploy.cli import app

    r = CliRunner().invoke(app, ["chaos", "--connect", "tcp/10.1.2.3:7447", "--count", "5"])
    assert r.exit_code == 2 and "--allow-remote" in r.output
    r = CliRunner().invoke(app, ["chaos", "--connect", "tcp/127.0.0.1:1", "--count", "1000000"])
    assert r.exit_code == 2 and "capped" in r.output
