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
            with pytest.raises(CodecError):
                decode(bad, Clock)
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
