import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import WorldParams
from tests.unit.scenes import fleet_from, random_fleet
from vehicle_interactor.cyber_lane import cyber_lane, cyber_lane_neighbors, cyber_lane_state, nearest_front_back
from vehicle_interactor.geometry import CYBER_LANE_SOURCES, FIRST_CROSS, SECOND_CROSS

W = WorldParams()
O = W.conflict_offset


@given(lane=st.integers(0, 3), pos=st.floats(-5, 150), which=st.sampled_from(["first", "second"]))
def test_projection_keeps_distance_to_shared_conflict_point(lane, pos, which):
    other = FIRST_CROSS[lane] if which == "first" else SECOND_CROSS[lane]
    ego_cp, other_cp = (O, -O) if which == "first" else (-O, O)  # positions of the shared point on each lane
    fleet = fleet_from([(lane, 100.0, 10.0), (int(other), pos, 10.0)])
    view = cyber_lane(fleet, O)
    column = fleet.capacity * (1 if which == "first" else 2)  # slot 0 of that source lane
    projected = view.gap[view.ego_index(0, lane, 0), column] + 100.0
    assert np.isclose(projected - ego_cp, pos - other_cp)


def brute_force_neighbors(fleet, b, lane, slot, n):
    """All vehicles of ego's lane and both crossing lanes, projected by hand, sorted by |gap|."""
    ego = fleet.position[b, lane, slot]
    found = []
    for src_index, src in enumerate(CYBER_LANE_SOURCES[lane]):
        shift = (0.0, 2 * O, -2 * O)[src_index]
        for k in range(fleet.capacity):
            if not fleet.active[b, src, k] or (src == lane and k == slot):
                continue
            found.append((abs(fleet.position[b, src, k] + shift - ego), fleet.position[b, src, k] + shift - ego, fleet.velocity[b, src, k]))
    found.sort(key=lambda t: t[0])
    return found[:n]


@settings(max_examples=40, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_neighbour_selection_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    fleet = random_fleet(rng, batch=2, capacity=4)
    state = cyber_lane_state(fleet, O, n_neighbors=5, pad_gap=200.0)
    assert state.shape == (fleet.active.sum(), 24)
    for row, (b, lane, slot) in enumerate(zip(*np.nonzero(fleet.active))):
        expected = brute_force_neighbors(fleet, b, lane, slot, 5)
        s = state[row]
        assert np.allclose(s[:2], [fleet.position[b, lane, slot], fleet.velocity[b, lane, slot]], atol=1e-4)
        gaps = s[4::4]
        for i in range(5):
            if i < len(expected):
                assert np.isclose(abs(gaps[i]), expected[i][0], atol=1e-3)
            else:
                assert gaps[i] == 200.0 and (s[4 + 4 * i + 1 : 4 + 4 * i + 4] == 0).all()


def test_state_layout_by_hand():
    fleet = fleet_from([(0, 100.0, 10.0), (0, 90.0, 11.0), (2, 95.0, 12.0)])
    state = cyber_lane_state(fleet, O)
    assert state.shape == (3, 24) and state.dtype == np.float32
    ego = state[0]  # N->S slot 0 comes first in nonzero order
    assert np.allclose(ego[:4], [100, 10, 0, 0])
    # nearest: E->W vehicle projected to 95 + 10 = 105 (gap +5), then the same-lane leader (gap −10)
    assert np.allclose(ego[4:8], [5, 12, 0, 0]) and np.allclose(ego[8:12], [-10, 11, 0, 0])
    assert np.allclose(ego[12:16], [200, 0, 0, 0])


def test_front_back_and_arrival_time_filter():
    fleet = fleet_from([(0, 100.0, 10.0), (0, 90.0, 10.0), (2, 95.0, 10.0)])
    fb = nearest_front_back(cyber_lane(fleet, O))
    assert fb.d_front[0] == 10.0 and fb.d_back[0] == 5.0
    # ego reaches its conflict point in 9.5 s, the E->W vehicle its in 10.0 s: filtered at 0.4 s
    filtered = nearest_front_back(cyber_lane(fleet, O, arrival_time_filter=0.4))
    assert np.isinf(filtered.d_back[0])
    kept = nearest_front_back(cyber_lane(fleet, O, arrival_time_filter=0.6))
    assert kept.d_back[0] == 5.0


def test_neighbors_when_fewer_candidates_than_n():
    fleet = fleet_from([(0, 100.0, 10.0)], capacity=1)
    idx, found = cyber_lane_neighbors(cyber_lane(fleet, O), 5)
    assert idx.shape == (1, 5) and not found.any()


@settings(max_examples=60, deadline=None)
@given(
    rows=st.lists(st.lists(st.one_of(st.floats(0, 1e4), st.just(float("inf"))), min_size=1, max_size=40), min_size=1, max_size=8),
    n=st.integers(1, 6),
)
def test_smallest_per_row_equals_a_full_sort(rows, n):
    from vehicle_interactor.cyber_lane import smallest_per_row

    width = max(len(r) for r in rows)
    values = np.array([r + [float("inf")] * (width - len(r)) for r in rows])
    n = min(n, width)
    idx, found = smallest_per_row(values, n)
    expected = np.sort(values, axis=1)[:, :n]
    got = np.take_along_axis(values, idx, axis=1)
    assert np.allclose(got, expected, rtol=1e-12) or np.array_equal(got, expected)
    assert (found == np.isfinite(expected)).all()
    assert all(len(set(r)) == n for r in idx.tolist())  # n distinct columns per row
