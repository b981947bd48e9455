import numpy as np
import pytest

from common.config import RuleParams, WorldParams, load_config
from vehicle_interactor.cyber_lane import FrontBack
from vehicle_interactor.geometry import CP_FIRST, CP_SECOND
from vehicle_interactor.rule import earliest_arrival, latest_arrival, mix_actions, safety_value
from vehicle_interactor.world import World

W, R = WorldParams(), RuleParams()


def fb(d_front=np.inf, d_back=np.inf, v_front=np.nan, v_back=np.nan, a_front=0.0):
    arr = lambda x: np.array([float(x)])  # noqa: E731
    return FrontBack(arr(d_front), arr(d_back), arr(v_front), arr(v_back), arr(a_front))


def test_safety_value_by_hand():
    # nearest ahead at 20 m, not closing: SV_s = 10·ln 2, SV_t = 2, SV_acc = 0.2·1·12·ln(min(2, 1.5))
    sv = safety_value(fb(d_front=20, v_front=10, a_front=1.0), np.array([10.0]), R)
    assert np.isclose(sv[0], 10 * np.log(2) + 2 + 0.2 * 12 * np.log(1.5))
    # closing at 10 m/s from 5 m: TTC 0.5 s → SV_t = −(1.5 / tanh 0.5)²
    sv = safety_value(fb(d_front=5, v_front=3), np.array([13.0]), R)
    assert np.isclose(sv[0], 10 * np.log(0.5) - (1.5 / np.tanh(0.5)) ** 2)
    # closer still: the sum is clipped at SV_min
    assert safety_value(fb(d_front=2, v_front=3), np.array([13.0]), R)[0] == -20.0
    # nobody around: the safety value saturates at SV_max
    assert safety_value(fb(), np.array([10.0]), R)[0] == 20.0


def test_arrival_bounds():
    d = W.lane_length - W.conflict_offset
    early = earliest_arrival(d, 10.0, 2.0, 13.0)
    assert np.isclose(early, 1.5 + (145 - (169 - 100) / 4) / 13)
    assert latest_arrival(d, 10.0, 2.0, 6.0, 13.0) > early + 5


def conflict_point_times(world, steps):
    """(conflict point, time) of every first/second conflict-point passage, measured."""
    o = world.world_params.conflict_offset
    passages = []
    for _ in range(steps):
        f = world.fleet
        before = f.position.copy(), f.active.copy(), f.vehicle_id.copy()
        world.step()
        f = world.fleet
        for mark, cps in ((o, CP_FIRST), (-o, CP_SECOND)):
            crossed = before[1] & (before[0] > mark) & (f.position[:, :, : before[0].shape[2]] <= mark)
            for b, lane, _ in zip(*np.nonzero(crossed)):
                passages.append((b, cps[lane], world.time))
    return passages


def test_reservations_keep_crossing_vehicles_apart_at_every_conflict_point():
    world = World(load_config(), [2100.0, 1800.0], seed=3)
    passages = conflict_point_times(world, 1500)
    assert len(passages) > 300
    for b in (0, 1):
        for cp in range(4):
            t = np.sort([p[2] for p in passages if p[0] == b and p[1] == cp])
            # crossing vehicles are ≥ slot_separation apart (minus one step of measurement resolution)
            assert np.diff(t).min() >= R.slot_separation - W.dt - 1e-9


def test_mixing_is_eq_weighted_operation():
    assert np.allclose(mix_actions("model+rule", np.array([2.0]), np.array([-1.0]), 0.5), [0.5])
    with pytest.raises(ValueError, match="unknown driving mode"):
        mix_actions("fast", None, None, 0.5)
