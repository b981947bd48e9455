import numpy as np

from common.config import WorldParams
from vehicle_interactor.metrics import Tally, count_entries, count_exits, count_new_collisions, jerk_squared, summarize

W = WorldParams()


def test_metrics_equal_hand_computed_values():
    tally = Tally.zeros(1)
    count_entries(tally, np.array([3]))
    count_new_collisions(tally, np.array([[True, False, False]]))
    # two vehicles complete: 155 m in 12.4 s and in 15.5 s; jerk sums 40 over 100 steps, 10 over 125
    exiting = np.array([[True, True, False]])
    count_exits(tally, exiting, np.array([[12.4, 15.5, 1.0]]), np.array([[40.0, 10.0, 99.0]]), np.array([[100, 125, 3]]), W.road_length)
    m = summarize(tally, waiting=np.array([2]))[0]
    assert m["vehicles"] == 3 and m["completed"] == 2 and m["collided"] == 1 and m["waiting"] == 2
    assert np.isclose(m["collision_ratio"], 1 / 3)
    assert np.isclose(m["mean_velocity"], (155 / 12.4 + 155 / 15.5) / 2)
    assert np.isclose(m["discomfort_sum"], 25.0)
    assert np.isclose(m["discomfort_per_step"], (0.4 + 0.08) / 2)


def test_jerk_is_change_of_acceleration_per_step():
    assert np.allclose(jerk_squared(np.array([1.0, -3.0]), np.array([0.5, 0.0]), 0.1), [25.0, 900.0])


def test_empty_run_reports_zeros():
    m = summarize(Tally.zeros(1), np.array([0]))[0]
    assert m["vehicles"] == 0 and m["collision_ratio"] == 0.0 and m["mean_velocity"] == 0.0
