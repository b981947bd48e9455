import pytest
import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from edge_trainer.trainer import eq13_threshold
from vehicle_interactor.daemon import UploadCounters
from vehicle_interactor.selection import LastUploads, adaptive_keep, novelty, select_for_upload


def test_without_model_or_threshold_everything_is_uploaded():
    assert select_for_upload(None, 0.1) is None
    assert select_for_upload(np.array([0.0, 1.0]), None) is None
    assert eq13_threshold(np.linspace(0, 1, 48), 0.0) is None  # p = 0: no threshold at all


def test_upload_only_above_threshold():
    assert select_for_upload(np.array([0.1, 0.2, 0.3]), 0.2).tolist() == [False, False, True]


@given(st.lists(st.floats(0, 10, allow_nan=False), min_size=48, max_size=48), st.sampled_from([0.01, 0.02, 0.05, 0.1, 0.3]))
def test_threshold_of_a_batch_discards_about_p_of_that_batch(losses, p):
    losses = np.array(losses)
    th = eq13_threshold(losses, p)
    kept = select_for_upload(losses, th)
    assert kept.sum() <= len(losses) - int(np.floor(p * 48)) - 1  # sorted[0..⌊pB⌋] all fall at or below Th


def test_counters_per_vehicle_and_total():
    c = UploadCounters()
    c.add("v1", generated=3, uploaded=1, bytes_sent=100)
    c.add("v2", generated=2, uploaded=2, bytes_sent=200)
    assert c.totals() == {"generated": 5, "uploaded": 3, "discarded": 2, "bytes_sent": 300}
    assert c.per_vehicle()["v1"] == {"generated": 3, "uploaded": 1, "discarded": 2, "bytes_sent": 100}


def test_per_vehicle_table_is_bounded_and_totals_stay_exact():
    c = UploadCounters(max_vehicles=3)
    for i in range(10):
        c.add(f"v{i}", generated=2, uploaded=1, bytes_sent=10)
    assert list(c.per_vehicle()) == ["v7", "v8", "v9"]  # the newest vehicles
    assert c.totals() == {"generated": 20, "uploaded": 10, "discarded": 10, "bytes_sent": 100}


def test_novelty_is_the_largest_scaled_change():
    last = np.zeros((2, 24), np.float32)
    now = last.copy()
    now[0, 0] = 150.0 * 24 * 0.01  # the mean scaled state change of row 0 is 0.01
    assert novelty(now, np.array([0.0, 0.3]), last, np.zeros(2)).tolist() == pytest.approx([0.01, 0.1])


def test_adaptive_keeps_first_steps_changed_steps_and_badly_predicted_steps():
    change = np.array([0.0, 0.0, 0.5, 0.0])
    seen = np.array([False, True, True, True])
    assert adaptive_keep(change, seen, None, 0.02, 0.05).tolist() == [True, False, True, False]
    losses = np.array([0.0, 0.0, 0.0, 0.2])
    assert adaptive_keep(change, seen, losses, 0.02, 0.05).tolist() == [True, False, True, True]


@given(st.lists(st.integers(0, 50), min_size=1, max_size=200))
def test_last_uploads_remembers_the_latest_per_vehicle(ids):
    mem = LastUploads(24)
    latest = {}
    for step, v in enumerate(ids):
        state = np.full((1, 24), step, np.float32)
        mem.remember(np.array([v]), state, np.array([float(step)]))
        latest[v] = step
    seen, states, actions = mem.lookup(np.array(sorted(latest) + [999]))
    assert seen.tolist() == [True] * len(latest) + [False]
    assert actions[:-1].tolist() == [latest[v] for v in sorted(latest)] and (states[:-1, 3] == actions[:-1]).all()
    mem.clear()
    assert not mem.lookup(np.array(ids))[0].any()
