import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from edge_trainer.trainer import eq13_threshold
from vehicle_interactor.daemon import UploadCounters, select_for_upload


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
