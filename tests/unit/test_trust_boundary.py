"""Every subscriber, fed what a hostile peer can send: schema-valid extremes, mutated copies, garbage.

Each test drives the daemon's own callback (the code path its Zenoh subscriber runs) with fake samples
and checks the issue's promise: nothing raises out of a callback, nothing invalid is stored or used,
and every message is either accepted or counted as a refusal.
"""

from __future__ import annotations

import tempfile
from contextlib import contextmanager
from pathlib import Path

import msgpack
import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from cloud_aggregator.checkpoint import Checkpoint, save_checkpoint
from cloud_aggregator.daemon import CloudAggregator
from common import keys
from common.bus import Message
from common.codec import encode, weights_to_wire
from common.config import load_config
from common.messages import EXPERIENCE_RECORD, Clock, EdgeModel, LocalUpdate, RoundStart, Threshold, experience_records
from common.policy import expected_shapes, initial_arrays
from common.runtime import StopFlag
from common.state_layout import DEFAULT_FEATURES
from common.validation import ROW_REASONS, Bounds, experience_row_problems
from common.wire_limits import limits_from_config
from edge_trainer.daemon import EdgeTrainer
from vehicle_interactor.daemon import VehicleInteractor
from tests.unit.fakes import FakePayload, FakeSample, FakeSession, LengthOnlyPayload
from tests.unit.test_trainer_rounds import trainer_in_run

RUN = "0123456789abcdef"
EXTREME = st.one_of(
    st.floats(allow_nan=True, allow_infinity=True),
    st.sampled_from([0.0, -0.0, 1e39, -1e39, 1e300, -1e300, 3.0, 3.0001, -3.0001, 1e-45, 5e8, 200.0, 1e6]),
)
COUNT = st.one_of(st.integers(min_value=-5, max_value=2**64 - 1), st.sampled_from([0, 1, 10**9]))
SUITE = settings(max_examples=60, suppress_health_check=[HealthCheck.function_scoped_fixture, HealthCheck.too_slow])


def config(tmp_path):
    tmp_path = Path(tempfile.mkdtemp(dir=tmp_path))
    return load_config(None, [f"store.path={tmp_path / 'store'}", f"federation.checkpoint_dir={tmp_path / 'ckpt'}"])


def weights(scale: float = 0.1):
    rng = np.random.default_rng(0)
    return weights_to_wire({n: rng.normal(0, 1, s) * scale for n, s in expected_shapes(64).items()})


def raw(msg) -> dict:
    return msgpack.unpackb(encode(msg), raw=False)


def mutate(data: bytes, how: int, where: int, junk: bytes) -> bytes:
    """A truncated, bit-flipped, spliced or bloated copy of a live payload."""
    i = where % max(len(data), 1)
    return [data[:i], data[:i] + bytes([data[i] ^ 0xFF]) + data[i + 1:], data[:i] + junk + data[i:], data + junk * 50][how]


PAYLOAD_EDIT = st.tuples(st.integers(0, 3), st.integers(0, 10**6), st.binary(min_size=1, max_size=64))


def feed(callback, key: str, payloads: list[bytes]) -> None:
    for data in payloads:
        callback(FakeSample(key, data))  # must never raise


# ------------------------------------------------------------------------------ edge trainer

@contextmanager
def fresh_trainer(tmp_path):
    """A new trainer with a store of its own (hypothesis runs many examples in one test)."""
    t = EdgeTrainer(config(tmp_path), FakeSession(), "A", 300.0, StopFlag(install=False))
    try:
        yield t
    finally:
        t.store.close()


def record_bytes(state, action, sim_time, loss, version) -> bytes:
    """One binary experience record carrying whatever values (float32 casts: 1e39 becomes inf), of the
    layout the trainers of config() read, so its values reach the receipt check."""
    with np.errstate(over="ignore", invalid="ignore"):
        rec = experience_records(np.asarray(state, dtype=np.float64), [action], [np.nan if loss is None else loss],
                                 sim_time, version % 2**32, DEFAULT_FEATURES)
    return rec.tobytes()


@SUITE
@given(values=st.lists(st.tuples(st.lists(EXTREME, min_size=24, max_size=24), EXTREME, EXTREME,
                                 st.one_of(st.none(), EXTREME), COUNT), min_size=1, max_size=8),
       edits=st.lists(PAYLOAD_EDIT, max_size=6))
def test_trainer_experience_extremes_never_reach_the_store(tmp_path, values, edits):
    with fresh_trainer(tmp_path) as trainer:
        payloads = [record_bytes(*v) for v in values]
        live = record_bytes(np.zeros(24), 0.5, 1.0, None, 0)
        payloads += [mutate(live, *e) for e in edits] + [b"", b"\xc1", msgpack.packb([1, 2]), live * 2]
        feed(trainer.on_experience, keys.experience("A", "v1"), payloads)
        feed(trainer.on_experience, keys.experience("B", "v1"), [live])  # another intersection's key
        trainer.drain_inbox()
        assert trainer.received + trainer.rejects.total() == len(payloads) + 1
        assert len(trainer.store) == trainer.received
        b = Bounds.from_config(trainer.cfg)
        n = len(trainer.store)
        problems = experience_row_problems(b, trainer.store.states, trainer.store.actions, np.ones(n), np.full(n, np.nan))
        assert (problems == -1).all()


def test_trainer_refuses_out_of_bounds_rows_at_receipt(tmp_path):
    """The receipt check is the one bounds check of an arriving row (the store checks only form): each
    row out of bounds is refused and counted for its reason, the rows beside it are stored."""
    with fresh_trainer(tmp_path) as trainer:
        state = np.ones(24)
        far = state.copy()
        far[0] = 1e6
        rows = [(state, 0.5, 1.0, None, 0), (state, 10.0, 1.0, None, 0), (far, 0.5, 1.0, None, 0),
                (state, 0.5, -1.0, None, 0), (state, 0.5, 1.0, -1.0, 0), (state, -0.5, 2.0, 0.25, 0)]
        feed(trainer.on_experience, keys.experience("A", "v1"), [record_bytes(*r) for r in rows])
        assert trainer.rejects.total() == 0  # the form passes: the values are checked when the inbox drains
        trainer.drain_inbox()
        assert dict(trainer.rejects.counts) == {f"experience:{r}": 1 for r in ROW_REASONS}
        assert trainer.received == len(trainer.store) == 2
        np.testing.assert_array_equal(trainer.store.actions, [0.5, -0.5])


@SUITE
@given(clocks=st.lists(st.tuples(EXTREME, COUNT, COUNT, st.sampled_from([RUN, "fedcba9876543210", "bad"])), max_size=10))
def test_trainer_clock_cannot_jump_or_run_backwards(tmp_path, clocks):
    with fresh_trainer(tmp_path) as trainer:
        trainer.trained_sim_time = 30.0
        template = raw(Clock(run_id=RUN, intersection="A", sim_time=0.0, generated=0, uploaded=0))
        payloads = [msgpack.packb(template | {"sim_time": t, "generated": g, "uploaded": u, "run_id": r}) for t, g, u, r in clocks]
        accepted = 0
        limit = trainer.trained_sim_time + trainer.cfg.learning.max_lead_s + trainer.cfg.limits.clock_slack_s
        for data in payloads:
            last, refused = (trainer.clock, trainer.clock_run), trainer.rejects.total()
            trainer.on_clock(FakeSample(keys.edge_clock("A"), data))
            if trainer.rejects.total() == refused:
                accepted += 1
                assert 0 <= trainer.clock <= limit
                assert trainer.clock_run != last[1] or trainer.clock >= last[0]
            else:
                assert (trainer.clock, trainer.clock_run) == last
        assert accepted + trainer.rejects.total() == len(payloads)


@SUITE
@given(rounds=st.lists(st.tuples(COUNT, st.sampled_from([RUN, "fedcba9876543210"]), EXTREME, st.sampled_from(
    ["density", "median", "evil"]), st.sampled_from([0.1, 1e4])), max_size=8))
def test_trainer_takes_only_rounds_of_its_run_within_a_step(tmp_path, rounds):
    with fresh_trainer(tmp_path) as trainer:
        template = raw(RoundStart(run_id=RUN, round=5, weights=weights(), deadline_s=60.0, strategy="density", global_version=1))
        big = raw(RoundStart(run_id=RUN, round=5, weights=weights(1e4), deadline_s=60.0, strategy="density", global_version=1))
        for r, run, deadline, strategy, scale in rounds:
            base = big if scale > 1e3 else template
            data = msgpack.packb(base | {"round": r, "run_id": run, "deadline_s": deadline, "strategy": strategy})
            refused = trainer.rejects.total()
            trainer_in_run(trainer, RUN, 4)  # each round looked at alone: in run RUN after round 4, nothing pending
            trainer.on_round(data)
            took = None if trainer.rounds.pending_round is None else trainer.rounds.pending_round.msg
            assert (took is not None) != (trainer.rejects.total() == refused + 1)  # taken, or refused and counted
            if took is not None:
                assert took.run_id == RUN and 4 <= took.round <= 4 + trainer.cfg.limits.max_round_step
                assert took.strategy != "evil" and 0 < took.deadline_s <= trainer.cfg.limits.max_deadline_s
                trainer.maybe_start_round()  # loads the weights: never raises for what on_round let through


# ------------------------------------------------------------------------------ cloud aggregator

def aggregator_in_round(cfg, round_: int, trainers: list[str]) -> CloudAggregator:
    """An aggregator of run RUN whose round ``round_`` is open, expecting ``trainers``: resumed from a
    checkpoint of the round before, the trainers' tokens seen, one tick of the core."""
    Path(cfg.federation.checkpoint_dir).mkdir(parents=True, exist_ok=True)
    (Path(cfg.federation.checkpoint_dir) / "run_id").write_text(RUN + "\n")
    if round_ > 0:
        save_checkpoint(cfg.federation.checkpoint_dir, Checkpoint(round_ - 1, initial_arrays(0), "density", round_))
    ca = CloudAggregator(cfg, FakeSession(), StopFlag(install=False))
    for x in trainers:
        ca.on_alive(keys.alive(keys.ROLE_ET, x), True)
    ca.core.tick(0.0)
    assert ca.core.open_round.number == round_ and ca.core.open_round.expected == set(trainers)
    return ca


@SUITE
@given(updates=st.lists(st.tuples(COUNT, st.sampled_from(["A", "B", "Z"]), EXTREME, COUNT, EXTREME, COUNT,
                                  st.sampled_from([RUN, "fedcba9876543210"]), st.sampled_from([0.1, -1.0, 1e4])),
                        max_size=8),
       edits=st.lists(PAYLOAD_EDIT, max_size=4))
def test_aggregator_keeps_only_plausible_updates_of_its_open_round(tmp_path, updates, edits):
    ca = aggregator_in_round(config(tmp_path), 3, ["A", "B"])
    def update(scale: float = 0.1) -> LocalUpdate:
        return LocalUpdate(run_id=RUN, round=3, intersection="A", weights=weights(scale), density=300.0, samples=10,
                           train_loss=0.1, steps=600)

    w = {scale: raw(update(scale))["weights"] for scale in (0.1, -1.0, 1e4)}
    template = raw(update())
    payloads = [(x, msgpack.packb(template | {"round": r, "intersection": x, "density": d, "samples": n, "train_loss": loss,
                                              "steps": steps, "run_id": run, "weights": w[scale]}))
                for r, x, d, n, loss, steps, run, scale in updates]
    payloads += [("A", mutate(encode(update()), *e)) for e in edits]
    results = ca.core.open_round.results
    for x, data in payloads:
        refused, before = ca.rejects.total(), dict(results)
        ca.on_update(FakeSample(keys.cloud_update(x), data))
        assert (ca.rejects.total() == refused + 1) != (results.get(x) is not before.get(x) and x in results)
    b = Bounds.from_config(ca.cfg)
    for x, result in results.items():
        assert x in {"A", "B"} and 0 < result.density <= b.max_density and result.samples <= b.max_samples
        assert all(np.isfinite(a).all() and np.abs(a).max() <= b.max_weight_abs for a in result.arrays.values())
    if results:
        out = ca.core.strategy.aggregate_fit(ca.core.arrays, list(results.values()), ca.cfg.federation.server_lr)
        assert all(np.isfinite(a).all() for a in out.arrays.values())


# ------------------------------------------------------------------------------ vehicle interactor

@SUITE
@given(thresholds=st.lists(st.tuples(st.one_of(st.none(), EXTREME), EXTREME, COUNT, st.sampled_from(["A", "B"])), max_size=8),
       models=st.lists(st.tuples(COUNT, st.sampled_from([0.1, 1e4]), st.sampled_from(["A", "B"])), max_size=4),
       edits=st.lists(PAYLOAD_EDIT, max_size=4))
def test_vehicle_uses_only_plausible_models_and_thresholds(tmp_path, thresholds, models, edits):
    vi = VehicleInteractor(config(tmp_path), FakeSession(), "A", 300.0, StopFlag(install=False))
    vi.on_threshold(encode(Threshold(intersection="A", threshold=0.1, model_version=1, trained_sim_time=100.0)))
    vi.resume_clock()  # a restarted vehicle: its clock continues at the trainer's 100 s
    assert (vi.sim_clock, vi.resumed) == (100.0, True)
    th = raw(Threshold(intersection="A", threshold=0.1, model_version=1, trained_sim_time=50.0))
    payloads = [("th", msgpack.packb(th | {"threshold": t, "trained_sim_time": tt, "train_steps": n, "intersection": x}))
                for t, tt, n, x in thresholds]
    good_model = raw(EdgeModel(intersection="A", version=1, weights=weights()))
    big = raw(EdgeModel(intersection="A", version=1, weights=weights(1e4)))
    payloads += [("model", msgpack.packb((big if s > 1e3 else good_model) | {"version": v, "intersection": x}))
                 for v, s, x in models]
    payloads += [("model", mutate(encode(EdgeModel(intersection="A", version=2, weights=weights())), *e)) for e in edits]
    b = Bounds.from_config(vi.cfg)
    for what, data in payloads:
        refused, policy, threshold = vi.rejects.total(), vi.policy, vi.threshold
        decision = (vi.on_threshold if what == "th" else vi.on_model)(data)  # None: refused before the core
        taken = decision is not None and decision.taken
        assert (vi.policy is not policy) == (what == "model" and taken)
        assert vi.rejects.total() - refused == (0 if taken else 1) or (what == "model" and decision.outcome == "passed_over"
                                                                       and vi.rejects.total() == refused
                                                                       and vi.model_version > 0)  # an older version: kept ours
        if what == "th":
            assert vi.threshold == threshold if not taken else vi.threshold is None or 0 <= vi.threshold <= b.max_loss
        assert 0 <= vi.trained_sim_time <= vi.sim_clock + vi.cfg.limits.clock_slack_s
    if vi.policy is not None:
        out = vi.policy(np.zeros((3, 24), dtype=np.float32))
        assert np.isfinite(out).all() and (np.abs(out) <= 3).all()


# ------------------------------------------------------------------------------ limits before decoding

HOSTILE = st.one_of(
    st.builds(lambda n: ("oversize", n), st.sampled_from([1, 1000, 10**6, 6 * 1024 * 1024])),  # bytes past the kind's cap
    st.builds(lambda n: ("bomb", msgpack.packb({str(i): None for i in range(n)})), st.integers(33, 5000)),
    st.builds(lambda n: ("bomb", msgpack.packb([None] * n)), st.integers(10_001, 20_000)),
    st.builds(lambda n: ("long_id", n), st.integers(65, 200_000)),
)


@SUITE
@given(attacks=st.lists(HOSTILE, min_size=1, max_size=6))
def test_every_subscriber_refuses_oversize_bombs_and_long_ids_before_they_cost_memory(tmp_path, attacks):
    """Each subscriber of each tier, fed payloads over its kind's cap, msgpack bombs and 65+ character ids:
    nothing raises, nothing is taken, every one is counted, and no oversized payload is even copied."""
    import resource

    cfg = config(tmp_path)
    trainer = EdgeTrainer(cfg, FakeSession(), "A", 300.0, StopFlag(install=False))
    vi = VehicleInteractor(cfg, FakeSession(), "A", 300.0, StopFlag(install=False))
    ca = aggregator_in_round(cfg, 0, ["A"])
    trainer_in_run(trainer, RUN, 0)
    Sample = Message  # noqa: N806 (what the bus hands a subscriber, the payload left as the attack made it)

    limits = limits_from_config(cfg)
    single = 64 * EXPERIENCE_RECORD.itemsize  # what a vehicle key may carry before it is refused unread
    # (callback, its refusal counter, the kind's byte cap)
    subscribers = [
        (lambda p: trainer.on_experience(Sample(keys.experience("A", "v1"), p)), trainer.rejects, single),
        (lambda p: trainer.on_experience_batch(Sample(keys.experience_batch("A"), p)), trainer.rejects,
         limits["experience_batch"].max_bytes),
        (lambda p: trainer.on_clock(Sample(keys.edge_clock("A"), p)), trainer.rejects, limits["clock"].max_bytes),
        (trainer.on_round, trainer.rejects, limits["round_start"].max_bytes),
        (trainer.on_global, trainer.rejects, limits["global_model"].max_bytes),
        (vi.on_model, vi.rejects, limits["edge_model"].max_bytes), (vi.on_threshold, vi.rejects, limits["threshold"].max_bytes),
        (vi.on_global, vi.rejects, limits["global_model"].max_bytes),
        (lambda p: ca.on_update(Sample(keys.cloud_update("A"), p)), ca.rejects, limits["local_update"].max_bytes),
    ]
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    try:
        for what, value in attacks:
            for callback, rejects, cap in subscribers:
                if what == "oversize":
                    payload = LengthOnlyPayload(cap + value)
                elif what == "long_id":  # a batch and a clock from an id far past 64 characters
                    payload = msgpack.packb({"schema_version": 2, "kind": "clock", "run_id": RUN, "intersection": "x" * value,
                                             "sim_time": 1.0, "generated": 1, "uploaded": 1})
                else:
                    payload = value
                if not isinstance(payload, LengthOnlyPayload):
                    payload = FakePayload(payload)
                counted = rejects.total()
                callback(payload)  # must never raise
                assert rejects.total() == counted + 1, (what, rejects.snapshot())
        assert not trainer.inbox_vehicles and trainer.rounds.pending_round is None and trainer.rounds.pending_global is None
        assert vi.policy is None and vi.threshold is None and not ca.core.open_round.results
        for label in {**trainer.rejects.snapshot(), **vi.rejects.snapshot(), **ca.rejects.snapshot()}:
            assert label.split(":")[1] in ("oversize", "too_many_items", "not_msgpack", "wrong_kind", "wire_form", "wire_version", "schema",
                                           "not_a_map", "unknown_kind", "too_large"), label
    finally:
        trainer.store.close()
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 150, f"refusing grew the peak RSS by {grown_mb:.0f} MB"
