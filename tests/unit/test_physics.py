import numpy as np
from hypothesis import given, settings
from hypothesis import strategies as st

from common.config import WorldParams
from tests.unit.scenes import fleet_from, random_fleet
from vehicle_interactor.geometry import CP_FIRST, CP_SECOND, FIRST_CROSS, SECOND_CROSS, lane_xy
from vehicle_interactor.physics import colliding, kinematics, vehicle_xy

W = WorldParams()
finite = st.floats(-1e6, 1e6, allow_nan=False)


@given(
    v=st.floats(W.v_min, W.v_max),
    action=st.one_of(finite, st.just(float("nan")), st.just(float("inf")), st.just(float("-inf"))),
    pos=st.floats(-10, 150),
)
def test_kinematics_respect_bounds_for_any_action(v, action, pos):
    p, v2, a, cmd = kinematics(np.array([pos]), np.array([v]), np.array([action]), W)
    assert W.v_min <= v2[0] <= W.v_max
    assert W.a_min - 1e-9 <= a[0] <= W.a_max + 1e-9
    assert W.a_min <= cmd[0] <= W.a_max
    # Eq. 1 with the effective acceleration: position always decreases, consistently with v
    assert np.isclose(pos - p[0], v * W.dt + 0.5 * a[0] * W.dt**2)
    assert pos - p[0] >= W.v_min * W.dt - 1e-9
    assert np.isclose(v2[0], v + a[0] * W.dt)


def test_kinematics_eq1_inside_limits():
    p, v, a, _ = kinematics(np.array([100.0]), np.array([10.0]), np.array([2.0]), W)
    assert np.isclose(p[0], 100 - 10 * 0.1 - 0.5 * 2 * 0.01)
    assert np.isclose(v[0], 10.2) and np.isclose(a[0], 2.0)


def test_conflict_points_are_shared_in_the_plane():
    o = W.conflict_offset
    for lane in range(4):
        for mine, theirs, other in ((o, -o, FIRST_CROSS[lane]), (-o, o, SECOND_CROSS[lane])):
            assert np.allclose(lane_xy(np.array(lane), np.array(mine), o), lane_xy(np.array(other), np.array(theirs), o))
        assert CP_FIRST[lane] == CP_SECOND[FIRST_CROSS[lane]]


def brute_force_collisions(fleet, world):
    x, y = vehicle_xy(fleet, world)
    out = np.zeros_like(fleet.active)
    idx = list(zip(*np.nonzero(fleet.active)))
    for i in idx:
        for j in idx:
            if i != j and i[0] == j[0] and np.hypot(x[i] - x[j], y[i] - y[j]) < world.collision_distance:
                out[i] = True
    return out


@settings(max_examples=60, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_collision_detection_equals_brute_force(seed):
    rng = np.random.default_rng(seed)
    fleet = random_fleet(rng, batch=2, capacity=5)
    # squeeze positions near the conflict zone so that collisions actually happen
    fleet.position[:] = rng.uniform(-8, 8, fleet.position.shape)
    assert (colliding(fleet, W) == brute_force_collisions(fleet, W)).all()


def test_collision_cases_by_hand():
    # same lane 1.9 m apart collide; 2.1 m do not
    assert colliding(fleet_from([(0, 50.0, 10), (0, 51.9, 10)]), W)[0, 0, :2].all()
    assert not colliding(fleet_from([(0, 50.0, 10), (0, 52.1, 10)]), W).any()
    # N->S at its first conflict point (+5) and E->W at its second (-5) are at the same spot
    assert colliding(fleet_from([(0, 5.0, 10), (2, -5.0, 10)]), W)[0, [0, 2], 0].all()
    # opposite lanes never meet
    assert not colliding(fleet_from([(0, 0.0, 10), (1, 0.0, 10)]), W).any()
