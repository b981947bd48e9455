"""Learning from the states the model visits: the reservation state, who the model drives, the safety fallback."""

import numpy as np
import pytest
from hypothesis import given
from hypothesis import strategies as st

from common.config import load_config
from common.policy import NumpyPolicy, initial_arrays
from common.validation import Bounds, experience_row_problems
from vehicle_interactor.cyber_lane import reservation_features
from vehicle_interactor.rule import dagger_actions, earliest_arrival, model_driven, own_lane_leader, shield_breaks
from vehicle_interactor.world import World

CFG = load_config(None, {"state.features": "reservation"})


def test_reservation_block_is_the_slot_the_expert_tracks():
    plan = np.array([12.0, np.nan, 9.0, 30.0])
    position = np.array([105.0, 80.0, 3.0, 155.0])  # the third has passed its first conflict point (offset 5)
    out = reservation_features(plan, position, now=10.0, offset=5.0, v_max=13.0)
    # 2 s left for 100 m: slack 13·2 − 100, mean speed 50 m/s (capped at 2·v_max = 26)
    assert out[0].tolist() == pytest.approx([26.0 - 100.0, 26.0, 2.0, 1.0])
    assert out[1].tolist() == [0.0, 0.0, 0.0, 0.0]  # no slot (the paper rule)
    assert out[2].tolist() == [0.0, 0.0, 0.0, 0.0]  # slot passed
    assert out[3, 2] == 15.0 and out[3, 3] == 1.0  # 20 s ahead reads as the 15 s horizon


@given(st.floats(0, 1), st.floats(0, 1))
def test_model_share_only_grows_its_set_of_vehicles(a, b):
    ids = np.arange(5000)
    low, high = sorted((a, b))
    assert not (model_driven(ids, low) & ~model_driven(ids, high)).any()


def test_model_share_is_about_the_share_asked_for():
    ids = np.arange(20_000)
    assert not model_driven(ids, 0.0).any() and model_driven(ids, 1.0).all()
    assert abs(model_driven(ids, 0.3).mean() - 0.3) < 0.02


def breaks(a_model, position, velocity, plan, lead_gap=np.inf, lead_v=0.0, a_rule=None):
    a_model = np.atleast_1d(np.asarray(a_model, dtype=float))
    a_rule = a_model if a_rule is None else np.atleast_1d(np.asarray(a_rule, dtype=float))
    return shield_breaks(a_model, a_rule, np.atleast_1d(position), np.atleast_1d(velocity), np.atleast_1d(plan), 0.0,
                         np.atleast_1d(lead_gap), np.atleast_1d(lead_v), CFG.world, CFG.rule).tolist()


def test_shield_keeps_slot_headway_zone_and_the_rules_neighbourhood():
    w, r = CFG.world, CFG.rule
    on_plan = 100.0 / 13.0  # 100 m to the first conflict point at v_max
    assert breaks([0.0, -3.0], [105.0, 105.0], [13.0, 13.0], [on_plan, on_plan]) == [False, False]  # one hard step is recoverable
    assert breaks(0.0, 105.0, 5.0, on_plan) == [True]  # at 5 m/s it cannot make a slot planned at v_max
    assert earliest_arrival(100.0, 5.0, r.comfort_accel, w.v_max) > on_plan
    assert breaks(0.0, 105.0, 13.0, on_plan + 0.5) == [False]  # early is recoverable by slowing down
    assert breaks(3.0, 105.0, 13.0, np.nan, lead_gap=8.0, lead_v=5.0) == [True]  # 8 m behind a slower leader
    assert breaks(1.0, 105.0, 8.0, np.nan) == [False]
    assert breaks(0.0, [w.conflict_offset + r.shield_zone_margin - 0.1, 0.0, -w.conflict_offset + 0.1], 13.0, np.nan) == [True] * 3
    assert breaks(0.0, w.conflict_offset + r.shield_zone_margin + 0.5, 13.0, np.nan) == [False]
    assert breaks(1.5, 105.0, 8.0, np.nan, a_rule=1.5 - r.shield_max_deviation - 0.01) == [True]  # strays from the rule
    assert breaks(1.5, 105.0, 8.0, np.nan, a_rule=1.5 - r.shield_max_deviation + 0.01) == [False]


def test_dagger_actions_pick_per_vehicle():
    a_model, a_rule = np.array([1.0, 1.0, 1.0]), np.array([-1.0, -1.0, -1.0])
    out = dagger_actions(a_model, a_rule, np.array([True, True, False]), np.array([False, True, False]))
    assert out.tolist() == [1.0, -1.0, -1.0]


def test_own_lane_leader_is_the_nearest_ahead_in_the_same_lane():
    w = World(CFG, [2100], seed=3, engine="numpy")
    for _ in range(200):
        w.step()
    f = w.fleet
    egos = np.nonzero(f.active)
    gap, v = own_lane_leader(f, egos)
    for i, (b, lane, slot) in enumerate(zip(*egos)):
        ahead = [f.position[b, lane, s] for s in range(f.capacity) if f.active[b, lane, s] and f.position[b, lane, s] < f.position[b, lane, slot]]
        expect = f.position[b, lane, slot] - max(ahead) if ahead else np.inf
        assert gap[i] == pytest.approx(expect)


def test_dagger_with_no_share_is_the_rule_and_both_engines_agree():
    policy = NumpyPolicy(initial_arrays(0))
    rule = World(CFG, [900], seed=4).run(60)
    none = World(CFG, [900], seed=4)
    for _ in range(600):
        none.step("dagger", policy, model_share=0.0)
    assert none.metrics() == rule
    runs = {}
    for engine in ("numpy", "compiled"):
        world = World(CFG, [900, 2100], seed=4, engine=engine)
        for _ in range(600):
            world.step("dagger", policy, want_experience=True, model_share=1.0)
        runs[engine] = (world.metrics(), world.shield_stats)
    assert runs["numpy"] == runs["compiled"]


def test_shield_keeps_an_untrained_model_collision_free_and_takes_over_only_when_on():
    policy = NumpyPolicy(initial_arrays(1))
    world = World(CFG, [2100], seed=6)
    for _ in range(900):
        world.step("dagger", policy, model_share=1.0)
    assert world.metrics()[0]["collided"] == 0 and world.shield_stats[2] > 0
    off = World(load_config(None, {"state.features": "reservation", "learning.shield": False}), [2100], seed=6)
    for _ in range(900):
        off.step("dagger", policy, model_share=1.0)
    assert off.shield_stats[2] == 0 and off.metrics()[0]["collided"] > 0


def test_reservation_states_pass_their_bounds_and_fail_the_papers():
    world = World(CFG, [300, 2100], seed=2)
    rows = []
    for _ in range(600):
        exp = world.step(want_experience=True)
        if exp is not None:
            rows.append(exp.state)
    states = np.concatenate(rows)
    zeros = np.zeros(len(states))
    nan = np.full(len(states), np.nan)
    assert (experience_row_problems(Bounds.from_config(CFG), states, zeros, zeros, nan) == -1).all()
    paper = Bounds.from_config(load_config(None, {"state.features": "paper"}))
    assert (experience_row_problems(paper, states, zeros, zeros, nan) >= 0).any()  # the slot block is out of a gap's range
