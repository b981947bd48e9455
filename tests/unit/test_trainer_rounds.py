"""The edge trainer's round protocol, driven alone (edge_trainer/rounds.py): no bus, no store, no torch."""

from __future__ import annotations

from hypothesis import given, settings
from hypothesis import strategies as st

from common.codec import weights_to_wire
from common.messages import GlobalModel, RoundStart
from common.policy import initial_arrays
from edge_trainer.rounds import (AdoptGlobal, CloudChanged, Refuse, Resend, RoundProtocol, RunJoined, RunPosition,
                                 StartRound)
from edge_trainer.store import ExperienceStore

RUN, OTHER = "0123456789abcdef", "fedcba9876543210"
STEP = 3  # limits.max_round_step's default
WEIGHTS = weights_to_wire(initial_arrays(0))
ARRAYS = {"decoded": "arrays"}  # the core never looks inside


def round_start(r: int, run: str = RUN, global_version: int | None = None) -> RoundStart:
    return RoundStart(run_id=run, round=r, weights=WEIGHTS, deadline_s=60.0, strategy="density",
                      global_version=r if global_version is None else global_version)


def global_model(r: int, run: str = RUN, version: int | None = None) -> GlobalModel:
    return GlobalModel(run_id=run, round=r, version=r + 1 if version is None else version, weights=WEIGHTS, strategy="density")


def in_run(run_id: str | None = RUN, last_round: int = -1, global_version: int = 0) -> RoundProtocol:
    """A core resumed at a position: what a restarted trainer builds from its store."""
    return RoundProtocol(STEP, RunPosition(run_id, last_round, global_version))


def trainer_in_run(et, run_id: str | None = RUN, last_round: int = -1, global_version: int = 0) -> None:
    """Put a daemon's (edge_trainer.daemon.EdgeTrainer) round protocol at a position, as if resumed there."""
    et.rounds = RoundProtocol(et.cfg.limits.max_round_step, RunPosition(run_id, last_round, global_version))


def train(core: RoundProtocol, update: bytes = b"update") -> RoundStart:
    """The training loop starts the pending round and finishes it, sending ``update``."""
    start = core.start_pending_round()
    core.round_finished(start.msg, update)
    return start.msg


def test_a_trainer_in_no_run_joins_the_aggregators_run_by_lookup_only():
    core = RoundProtocol(STEP)
    assert core.take_lookup(now=0.0) and not core.take_lookup(now=5.0)  # due at start, then not until something asks
    assert core.on_round(round_start(3), ARRAYS) == () and core.pending_round is None  # pushed: nothing to refuse
    assert core.on_global(global_model(2), ARRAYS) == () and core.pending_global is None
    assert core.lookup_due and core.take_lookup(now=5.0) and not core.take_lookup(now=5.5)
    core.on_round(round_start(3), ARRAYS)
    assert not core.take_lookup(now=5.5) and core.take_lookup(now=6.0)  # at most once a second, whatever arrives
    assert core.on_round(round_start(3), ARRAYS, looked_up=True) == (RunJoined(RUN, None, 3),)
    assert core.pending_round == StartRound(round_start(3), ARRAYS) and core.position == RunPosition(RUN, -1, 0)
    assert core.in_run and core.start_pending_round().msg.round == 3 and core.global_version == 3


def test_a_pushed_round_of_another_run_is_refused_and_makes_the_trainer_look_the_run_up():
    core = in_run(RUN, 4)
    core.lookup_due = False
    assert core.on_round(round_start(5, OTHER), ARRAYS) == (Refuse("round_start", "other_run", "round=5"),)
    assert core.lookup_due and core.pending_round is None
    assert core.on_global(global_model(5, OTHER), ARRAYS) == (Refuse("global_model", "other_run", "round=5 version=6"),)
    core.on_round(round_start(5), ARRAYS)
    core.start_pending_round()  # training round 5 of RUN when the lookup says the aggregator is in OTHER
    core.last_update = b"an update of RUN"
    assert core.on_round(round_start(0, OTHER), ARRAYS, looked_up=True) == (RunJoined(OTHER, RUN, 0),)
    assert (core.run_id, core.last_round, core.round, core.last_update) == (OTHER, -1, None, None)
    assert core.pending_round.msg == round_start(0, OTHER)  # its rounds count from scratch


def test_pushed_rounds_lie_within_max_round_step_of_the_newest_round():
    core = in_run(RUN, 4)
    refused = lambda r: core.on_round(round_start(r), ARRAYS) == (Refuse("round_start", "round_out_of_step", f"round={r}"),)  # noqa: E731
    assert refused(3) and refused(4 + STEP + 1) and refused(10**9)
    assert core.on_round(round_start(4 + STEP), ARRAYS) == () and core.pending_round.msg.round == 7
    assert core.newest_round() == 7  # a pending round counts: 10 is in step now
    assert core.on_round(round_start(10), ARRAYS) == () and core.pending_round.msg.round == 10
    assert core.on_global(global_model(14), ARRAYS) == (Refuse("global_model", "round_out_of_step", "round=14 version=15"),)
    assert core.last_round == 4


def test_a_looked_up_round_is_joined_whatever_the_step_and_later_pushes_count_from_it():
    """Back from a long cut: last finished round 1, the open round 9 joined by lookup, round 10 pushed
    before 9 is done here: 10 is in step with 9 (docs/DESIGN-CHOICES.md, "WAN faults")."""
    core = in_run(RUN, 1)
    assert core.on_round(round_start(9), ARRAYS, looked_up=True) == ()
    core.start_pending_round()
    assert core.on_round(round_start(10), ARRAYS) == () and core.pending_round.msg.round == 10
    assert core.on_round(round_start(30), ARRAYS)[0].reason == "round_out_of_step"


def test_a_re_pushed_last_round_is_redone_a_looked_up_copy_is_not():
    core = in_run(RUN, 4)
    core.on_round(round_start(4), ARRAYS, looked_up=True)  # the aggregator still waits for round 4: nothing to train
    assert core.pending_round is None
    core.on_round(round_start(4), ARRAYS)  # the aggregator re-runs round 4 (it lost it): redo it
    assert core.pending_round.msg.round == 4
    core.start_pending_round()
    core.on_round(round_start(4), ARRAYS)  # the same round while it trains: not started again
    assert core.pending_round is None
    core.on_round(round_start(5), ARRAYS)
    assert core.pending_round.msg.round == 5  # a newer one abandons it


def test_after_a_cut_the_last_update_is_resent_once_per_return_of_the_cloud():
    core = in_run(RUN, 3)
    core.on_round(round_start(4), ARRAYS)
    train(core, b"update 4")
    assert core.on_aggregator(True) == (CloudChanged(True, 4, False),)  # it appears after the update went into nowhere
    assert core.on_round(round_start(4), ARRAYS, looked_up=True) == (Resend(b"update 4", 4),)
    assert core.on_round(round_start(4), ARRAYS, looked_up=True) == ()  # still waiting, no cut since: no resend
    assert core.on_aggregator(True) == ()  # seen again while seen: no return
    assert core.on_aggregator(False) == (CloudChanged(False, 4, False),) and core.on_aggregator(True)
    assert core.on_round(round_start(4), ARRAYS, looked_up=True) == (Resend(b"update 4", 4),)
    assert core.pending_round is None  # the round is not trained again
    core.on_aggregator(False), core.on_aggregator(True)
    assert core.on_round(round_start(6), ARRAYS, looked_up=True) == ()  # a newer open round is joined instead
    assert core.pending_round.msg.round == 6 and not core.resend_due


def test_a_global_model_is_adopted_only_when_no_round_is_in_progress():
    core = in_run(RUN, 1, global_version=2)
    core.on_round(round_start(2), ARRAYS)
    core.start_pending_round()
    assert core.on_global(global_model(2), ARRAYS) == () and core.take_global() is None  # training round 2
    core.round_finished(core.round, b"update 2")
    adopt = core.take_global()
    assert adopt == AdoptGlobal(global_model(2), ARRAYS) and core.global_version == 3 and core.take_global() is None


def test_an_older_global_version_is_refused_and_the_same_one_ignored():
    core = in_run(RUN, 4, global_version=5)
    assert core.on_global(global_model(3, version=4), ARRAYS) == (Refuse("global_model", "older_version", "round=3 version=4"),)
    assert core.on_global(global_model(4, version=5), ARRAYS) == () and core.pending_global is None  # a round start had it
    core.on_global(global_model(5, version=7), ARRAYS)
    core.on_global(global_model(5, version=6), ARRAYS)
    core.global_version = 7  # a round start carried version 7 meanwhile
    assert core.take_global() is None and core.global_version == 7  # the pending one is no newer than ours by now


def test_the_newest_pending_global_model_is_kept_whatever_order_they_arrive_in():
    """While a round is in progress global models wait; one that arrives late and older (still newer than
    ours) must not replace the newest, or the trainer would adopt a model it already saw surpassed."""
    core = in_run(RUN, 4, global_version=5)
    core.on_round(round_start(5, global_version=5), ARRAYS)
    core.start_pending_round()
    newer, older = global_model(6, version=8), global_model(5, version=7)
    assert core.on_global(newer, ARRAYS) == () and core.on_global(older, ARRAYS) == ()
    assert core.pending_global == AdoptGlobal(newer, ARRAYS)
    core.round_finished(core.round, b"update 5")
    assert core.take_global() == AdoptGlobal(newer, ARRAYS) and core.global_version == 8


def test_a_round_start_sets_the_global_version_its_weights_are():
    core = in_run(RUN, 4, global_version=5)
    core.on_round(round_start(5, global_version=5), ARRAYS)
    assert core.start_pending_round() == StartRound(round_start(5, global_version=5), ARRAYS)
    assert core.global_version == 5 and core.round == round_start(5, global_version=5)


def test_a_finished_round_of_a_run_left_meanwhile_is_not_counted():
    core = in_run(RUN, 4)
    core.on_round(round_start(5), ARRAYS)
    old = core.start_pending_round().msg
    core.on_round(round_start(0, OTHER), ARRAYS, looked_up=True)  # joined while round 5 trained
    core.round_finished(old, b"update 5 of RUN")
    assert (core.run_id, core.last_round, core.last_update) == (OTHER, -1, None)


def test_only_a_trainer_in_a_run_with_the_cloud_gone_and_no_round_drives_on_untrained():
    assert not RoundProtocol(STEP).cut_off_and_idle()  # in no run yet: the vehicles wait for the first round
    core = in_run(RUN, 4)
    assert core.cut_off_and_idle()
    core.on_aggregator(True)
    assert not core.cut_off_and_idle()
    core.on_aggregator(False)
    core.on_round(round_start(5), ARRAYS)
    assert not core.cut_off_and_idle()  # a round is pending
    core.start_pending_round()
    assert not core.cut_off_and_idle()  # and then in progress


def test_a_restart_from_the_persisted_position_resumes(tmp_path):
    first = in_run(RUN, -1)
    for r in range(3):
        first.on_round(round_start(r), ARRAYS)
        train(first)
    store = ExperienceStore(tmp_path / "A.sqlite", 10)
    store.set_meta_many(first.position.meta())
    store.close()
    store = ExperienceStore(tmp_path / "A.sqlite", 10)
    position = RunPosition.read(store.get_meta)
    assert position == RunPosition(RUN, 2, 2) and store.quarantined == {}
    resumed = RoundProtocol(STEP, position)
    assert resumed.on_round(round_start(1), ARRAYS)[0].reason == "round_out_of_step"
    assert resumed.on_global(global_model(0), ARRAYS)[0].reason == "older_version"
    assert resumed.on_round(round_start(3), ARRAYS) == () and resumed.pending_round.msg.round == 3
    store.set_meta_many({"run_id": "not a run id", "last_round": -7})  # damaged: quarantined, the defaults used
    assert RunPosition.read(store.get_meta) == RunPosition(None, -1, 2)
    assert store.quarantined == {"meta:run_id": 1, "meta:last_round": 1}
    store.close()


# ------------------------------------------------------------------ the adapter (edge_trainer/daemon.py)
def test_the_daemon_loads_global_weights_the_same_way_whichever_message_brings_them(tmp_path):
    """RoundStart r+1 and GlobalModel r carry the model aggregated in round r: either way the weights are
    loaded, the vehicles told (an EdgeModel of that global version) and the position persisted."""
    import numpy as np

    from common.codec import decode, encode
    from common.config import load_config
    from common.messages import EdgeModel
    from common.runtime import StopFlag
    from edge_trainer.daemon import EdgeTrainer
    from tests.unit.fakes import FakeSession

    cfg = load_config(None, {"store.path": str(tmp_path / "store")})
    session = FakeSession()
    et = EdgeTrainer(cfg, session, "A", 300.0, StopFlag(install=False))
    trainer_in_run(et, RUN, 1, global_version=2)

    def adopted(seed: int, version: int) -> bool:
        sent = decode(session.puts[-1][1], EdgeModel)
        return (all(np.array_equal(et.learner.arrays()[k], v) for k, v in initial_arrays(seed).items())
                and sent.global_version == version == et.rounds.global_version
                and et.store.get_meta("global_version", None, lambda v: True) == version)

    et.on_round(encode(round_start(2, global_version=2).model_copy(update={"weights": weights_to_wire(initial_arrays(5))})))
    et.maybe_start_round()
    assert adopted(5, 2)
    et.rounds.round_finished(et.rounds.round, b"update 2")  # what finish_round reports once it has sent the update
    et.on_global(encode(global_model(2, version=3).model_copy(update={"weights": weights_to_wire(initial_arrays(6))})))
    et.maybe_adopt_global()
    assert adopted(6, 3) and et.rejects.snapshot() == {}
    et.persist()
    et.store.close()
    again = EdgeTrainer(cfg, FakeSession(), "A", 300.0, StopFlag(install=False))
    assert again.rounds.position == RunPosition(RUN, 2, 3)  # a restart resumes where it stood
    again.store.close()


def test_a_store_written_before_the_renames_resumes(tmp_path):
    """The meta keys of a store from before rounds.py: run_id, last_round, global_version, train_steps,
    and covered_sim_time (now trained_sim_time)."""
    from common.config import load_config
    from common.runtime import StopFlag
    from edge_trainer.daemon import EdgeTrainer
    from tests.unit.fakes import FakeSession

    cfg = load_config(None, {"store.path": str(tmp_path / "store")})
    old = ExperienceStore(tmp_path / "store" / "A.sqlite", 10)
    old.set_meta_many({"run_id": RUN, "last_round": 6, "global_version": 7, "train_steps": 420, "covered_sim_time": 21.0})
    old.close()
    et = EdgeTrainer(cfg, FakeSession(), "A", 300.0, StopFlag(install=False))
    assert et.rounds.position == RunPosition(RUN, 6, 7) and (et.learner.steps_taken, et.trained_sim_time) == (420, 21.0)
    et.trained_sim_time = 22.0
    et.persist()
    assert et.store.get_meta("trained_sim_time", None, lambda v: True) == 22.0
    et.store.close()


# ------------------------------------------------------------------ any sequence of messages and events
OFFSET = st.integers(-2, STEP + 2)  # a message's round, counted from the trainer's last round: near it, in step or not
EVENTS = st.one_of(
    st.tuples(st.sampled_from(["push", "lookup", "global"]), OFFSET, st.sampled_from([RUN, RUN, OTHER]), st.integers(0, 12)),
    st.tuples(st.just("alive"), st.booleans()),
    st.tuples(st.just("loop"), st.booleans()),  # the training loop looks: starts, adopts, finishes the round or not
)


@settings(max_examples=300, deadline=None)
@given(start=st.sampled_from([RunPosition(), RunPosition(RUN, 4, 5), RunPosition(OTHER, 0, 1)]),
       events=st.lists(EVENTS, max_size=60))
def test_within_a_run_the_last_round_never_goes_back_and_each_resend_is_of_the_last_round(start, events):
    core = RoundProtocol(STEP, start)
    resends_since_return = 0
    for e in events:
        before = core.position
        acts: tuple = ()
        if e[0] in ("push", "lookup", "global"):
            r, run, version = max(core.last_round + e[1], 0), e[2], e[3]
            if e[0] == "global":
                acts = core.on_global(global_model(r, run, min(version, r + 1)), ARRAYS)  # as validation lets through
            else:
                taken_before, newest = core.pending_round, core.newest_round()
                acts = core.on_round(round_start(r, run, min(version, r)), ARRAYS, looked_up=e[0] == "lookup")
                if e[0] == "push" and core.pending_round is not taken_before:  # a pushed round taken: ours, in step
                    assert run == before.run_id and before.last_round <= r <= newest + STEP
        elif e[0] == "alive":
            acts = core.on_aggregator(e[1])
            if e[1] and acts:
                resends_since_return = 0
        else:
            core.start_pending_round()
            core.take_global()
            if e[1] and core.round is not None:
                core.round_finished(core.round, f"update {core.round.round}".encode())
        joined = [a for a in acts if isinstance(a, RunJoined)]
        assert (core.run_id != before.run_id) == bool(joined)  # the run changes only by a joined lookup
        if not joined:
            assert core.last_round >= before.last_round
        for a in acts:
            if isinstance(a, Resend):
                resends_since_return += 1
                assert a.round == core.last_round and a.payload == f"update {a.round}".encode()
        assert resends_since_return <= 1  # once per return of the cloud
        assert core.round is None or core.round.run_id == core.run_id
