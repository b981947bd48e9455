"""The trainer pacing core alone: thresholds, the clock's resume, and when the world may step."""

from __future__ import annotations

import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from vehicle_interactor.lineage import TAKEN, refused
from vehicle_interactor.pacing import TrainerPacing

LEAD, SLACK, DT = 2.0, 5.0, 0.1


def test_the_world_holds_until_the_first_threshold_then_while_ahead_of_the_trainer():
    pacing = TrainerPacing(LEAD, SLACK)
    assert pacing.hold_reason() == "no_trainer_yet" and pacing.threshold is None
    assert pacing.offer_threshold(0.25, 0.0) == TAKEN and pacing.may_step()
    assert pacing.resume() is None and pacing.resumed  # nothing trained yet: the clock stays at 0
    pacing.sim_clock = LEAD
    assert pacing.may_step()  # exactly max_lead_s ahead may still step
    pacing.advance(DT)
    assert pacing.hold_reason() == "ahead_of_trainer"
    pacing.offer_threshold(0.2, 1.0)
    assert pacing.may_step() and pacing.threshold == 0.2


@pytest.mark.parametrize("lead, learn", [(0.0, True), (LEAD, False)])
def test_no_lead_or_no_learning_runs_free(lead, learn):
    pacing = TrainerPacing(lead, SLACK, learn=learn)
    pacing.advance(1000.0)
    assert pacing.may_step() and not pacing.trainer_seen


def test_a_restarted_vehicle_resumes_its_clock_once_at_the_trainers_trained_time():
    pacing = TrainerPacing(LEAD, SLACK)
    assert pacing.resume() is None and not pacing.resumed  # no threshold yet: nothing to resume from
    pacing.offer_threshold(0.1, 300.0)
    pacing.offer_threshold(0.1, 200.0)  # before the resume any trained time is believed; it only grows
    assert pacing.trained_sim_time == 300.0
    assert pacing.resume() == 0.0 and pacing.sim_clock == 300.0
    assert pacing.offer_threshold(0.1, 400.0).refused  # past the clock now that it has resumed
    assert pacing.resume() is None and pacing.sim_clock == 300.0  # once only


def test_after_the_resume_a_threshold_may_not_claim_more_time_than_was_simulated():
    pacing = TrainerPacing(LEAD, SLACK)
    pacing.offer_threshold(0.1, 100.0)
    pacing.resume()
    assert pacing.offer_threshold(0.3, 100.0 + SLACK + 0.01) == refused("trained_time_ahead")
    assert (pacing.threshold, pacing.trained_sim_time) == (0.1, 100.0)
    assert pacing.offer_threshold(0.3, 100.0 + SLACK) == TAKEN and pacing.trained_sim_time == 100.0 + SLACK


THRESHOLD = st.tuples(st.just("threshold"), st.one_of(st.none(), st.floats(0, 10)), st.floats(0, 500))
STEPS = st.tuples(st.just("steps"), st.integers(1, 60))


@settings(max_examples=300)
@given(events=st.lists(st.one_of(THRESHOLD, STEPS), max_size=30))
def test_a_clock_that_steps_when_allowed_stays_within_max_lead_of_the_trainer(events):
    """The world's loop (resume, then step while may_step) against thresholds arriving between its steps."""
    pacing = TrainerPacing(LEAD, SLACK)
    for what, *args in events:
        clock, trained = pacing.sim_clock, pacing.trained_sim_time
        if what == "threshold":
            decision = pacing.offer_threshold(*args)
            assert decision.taken == (not pacing.resumed or args[1] <= clock + SLACK)
        else:
            for _ in range(args[0]):
                pacing.resume()
                if pacing.may_step():
                    pacing.advance(DT)
            assert pacing.trainer_seen or pacing.sim_clock == 0.0  # nothing is simulated before the trainer is heard
        assert pacing.sim_clock >= clock and pacing.trained_sim_time >= trained
        if pacing.resumed:
            assert pacing.trained_sim_time <= pacing.sim_clock + SLACK
            assert pacing.sim_clock <= pacing.trained_sim_time + LEAD + DT + 1e-9
