"""A trainer cut off from the cloud lets its site drive on (edge_trainer/daemon.py, "Cut off from the cloud")."""

import time

from common.codec import decode
from common.config import load_config
from common.messages import Threshold
from common.runtime import StopFlag
from edge_trainer.daemon import EdgeTrainer
from tests.unit.fakes import FakeSession
from tests.unit.test_global_model import Alive
from tests.unit.test_trainer_rounds import trainer_in_run

RUN = "0123456789abcdef"


def trainer(tmp_path) -> tuple[EdgeTrainer, FakeSession]:
    session = FakeSession()
    cfg = load_config(None, {"store.path": str(tmp_path / "store")})
    et = EdgeTrainer(cfg, session, "D", 2100.0, StopFlag(install=False))
    trainer_in_run(et, RUN, 4)  # it took part in a run
    return et, session


def announced_trained_times(session: FakeSession) -> list[float]:
    return [decode(p, Threshold).trained_sim_time for k, p in session.puts if k.endswith("/threshold")]


def pass_time(et: EdgeTrainer, wall_s: float) -> None:
    """One pass of the idle loop after `wall_s` seconds of wall time."""
    et._last_pass = time.monotonic() - wall_s
    et.let_time_pass()


def test_a_reachable_cloud_holds_the_vehicles_as_before(tmp_path):
    et, session = trainer(tmp_path)
    et.on_aggregator_alive(*Alive(True))
    et.clock = 30.0
    pass_time(et, 0.5)
    assert et.trained_sim_time == 0.0 and et.cut_off_sim_s == 0.0 and announced_trained_times(session) == []


def test_cut_off_the_trained_time_follows_the_clock_at_most_at_wall_clock_pace(tmp_path):
    et, session = trainer(tmp_path)
    et.on_aggregator_alive(*Alive(True))
    et.on_aggregator_alive(*Alive(False))
    assert not et.rounds.cloud_reachable
    steps_before = et.learner.steps_taken
    et.clock = 30.0
    pass_time(et, 0.5)
    assert 0.5 <= et.trained_sim_time < 0.6  # half a second of wall time: half a simulated second, not the 30 s the clock shows
    pass_time(et, 0.05)
    assert et.trained_sim_time < 0.6  # at most ten passes a second
    for _ in range(100):
        pass_time(et, 1.0)
    assert et.trained_sim_time == 30.0  # never past the vehicles' clock
    assert et.cut_off_sim_s == 30.0 and et.learner.steps_taken == steps_before  # no step taken
    times = announced_trained_times(session)
    assert times == sorted(times) and times[-1] == 30.0  # the vehicles hear of it
    assert et.store.get_meta("trained_sim_time", 0.0, lambda v: True) == 30.0  # persisted: a restart resumes from it
    assert et.stats()["cut_off_sim_s"] == 30.0


def test_cut_off_a_round_in_progress_is_not_skipped_and_the_return_asks_for_the_open_round(tmp_path):
    et, _ = trainer(tmp_path)
    et.on_aggregator_alive(*Alive(False))
    et.on_round(round_start(5))
    et.maybe_start_round()  # training a round: its budget comes from the clock as before
    et.clock = 30.0
    pass_time(et, 0.5)
    assert et.trained_sim_time == 0.0
    et.rounds.lookup_due = False
    et.on_aggregator_alive(*Alive(True))
    assert et.rounds.cloud_reachable and et.rounds.lookup_due


def test_a_trainer_in_no_run_yet_does_not_let_time_pass(tmp_path):
    et, _ = trainer(tmp_path)
    trainer_in_run(et, None)
    et.clock = 30.0
    pass_time(et, 0.5)
    assert et.trained_sim_time == 0.0


def round_start(r: int, run: str = RUN) -> bytes:
    from common.codec import encode
    from common.messages import RoundStart
    from tests.unit.test_global_model import weights

    return encode(RoundStart(run_id=run, round=r, weights=weights(0), deadline_s=60.0, strategy="density", global_version=r))


def updates_put(session: FakeSession) -> list[bytes]:
    return [p for k, p in session.puts if k.startswith("ducf/cloud/update/")]


def test_back_from_a_cut_the_update_of_the_round_the_aggregator_still_waits_for_is_sent_again(tmp_path):
    et, session = trainer(tmp_path)
    et.rounds.last_update = b"the update of round 4"
    et.on_aggregator_alive(*Alive(True))  # the aggregator appears after the update was sent (into nowhere)
    et.on_round(round_start(4), looked_up=True)
    assert updates_put(session) == [b"the update of round 4"]
    session.puts.clear()
    et.on_round(round_start(4), looked_up=True)  # the aggregator still waiting, with no cut in between: no resend
    assert updates_put(session) == []
    et.on_aggregator_alive(*Alive(False))
    et.on_aggregator_alive(*Alive(True))
    et.on_round(round_start(4), looked_up=True)
    et.on_round(round_start(4), looked_up=True)
    assert updates_put(session) == [b"the update of round 4"] and et.updates_resent == 2
    assert et.rounds.pending_round is None  # the round is not trained again


def test_back_from_a_cut_a_newer_open_round_is_joined_not_answered_with_the_old_update(tmp_path):
    et, session = trainer(tmp_path)
    et.rounds.last_update = b"the update of round 4"
    et.on_aggregator_alive(*Alive(False))
    et.on_aggregator_alive(*Alive(True))
    et.on_round(round_start(6), looked_up=True)
    assert updates_put(session) == [] and et.rounds.pending_round.msg.round == 6


def test_rounds_pushed_after_a_round_joined_by_lookup_are_in_step(tmp_path):
    """Back from a long cut: the trainer last finished round 1, joins the open round 9 by lookup, and the
    aggregator pushes round 10 before round 9 is done here: 10 is in step with 9, not refused against 1."""
    et, _ = trainer(tmp_path)
    trainer_in_run(et, RUN, 1)
    et.on_round(round_start(9), looked_up=True)
    et.maybe_start_round()
    et.on_round(round_start(10))
    assert et.rejects.snapshot() == {} and et.rounds.pending_round.msg.round == 10
    et.on_round(round_start(30))
    assert et.rejects.snapshot() == {"round_start:round_out_of_step": 1}
