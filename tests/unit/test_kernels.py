"""The compiled kernels equal their numpy references bit for bit: on random scenes, and over whole runs."""

import numpy as np
import pytest
from hypothesis import assume, given, settings
from hypothesis import strategies as st

from common.config import load_config
from tests.unit.scenes import random_fleet
from vehicle_interactor import kernels
from vehicle_interactor.cyber_lane import cyber_lane, cyber_lane_state, nearest_front_back
from vehicle_interactor.fleet import Fleet
from vehicle_interactor.metrics import Tally, count_exits, count_new_collisions, jerk_squared
from vehicle_interactor.physics import colliding, kinematics
from vehicle_interactor.rule import plan_slots, reservation_rule
from vehicle_interactor.world import World

CFG = load_config()
W, R = CFG.world, CFG.rule
O = W.conflict_offset


def scene(seed: int, near_centre: bool = False) -> tuple[Fleet, float]:
    """A random fleet with bookings around `now`; half the scenes on a grid so that gaps tie."""
    rng = np.random.default_rng(seed)
    fleet = random_fleet(rng, batch=int(rng.integers(1, 4)), capacity=int(rng.integers(1, 7)), p_active=rng.uniform(0.2, 0.9))
    if near_centre:
        fleet.position[:] = rng.uniform(-8, 8, fleet.position.shape)
    if rng.random() < 0.5:  # positions on a grid, so that distances tie
        grid = rng.choice([0.5, 5.0])
        fleet.position[:] = np.round(fleet.position / grid) * grid
    now = float(rng.uniform(0, 100))
    booked = rng.random(fleet.position.shape) < 0.7
    fleet.plan_time[:] = np.where(booked, now + rng.uniform(-2, 15, fleet.position.shape), np.nan)
    fleet.steps[:] = rng.integers(0, 200, fleet.position.shape)
    fleet.jerk_sq_sum[:] = rng.uniform(0, 500, fleet.position.shape)
    fleet.arrival_time[:] = now - rng.uniform(1, 30, fleet.position.shape)
    fleet.collided[:] = rng.random(fleet.position.shape) < 0.2
    return fleet, now


def params(arrival_time_filter=None):
    return kernels.world_params(load_config(overrides={"rule.arrival_time_filter": arrival_time_filter}))


def observe(fleet, now, p, paper=False):
    return kernels.observe(
        fleet.active, fleet.position, fleet.velocity, fleet.acceleration, fleet.last_action, fleet.plan_time, now, p, 5, True, paper
    )


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), arrival_filter=st.sampled_from([None, 0.5, 3.0]))
def test_observe_equals_cyber_lane_state_and_the_rules(seed, arrival_filter):
    fleet, now = scene(seed)
    k, egos, state, rule, front_back = observe(fleet, now, params(arrival_filter), paper=True)
    assert k == fleet.used_slots()
    assume(k > 0)  # the references need a vehicle; the empty fleet is the next test
    view_fleet = fleet.view(k)  # the world works on the used slots, so do the references
    view = cyber_lane(view_fleet, O, arrival_filter)
    assert all((e == n).all() for e, n in zip(egos, np.nonzero(view_fleet.active)))
    assert np.array_equal(state, cyber_lane_state(view_fleet, O, 5, CFG.state.pad_gap, view=view))
    fb, lane = nearest_front_back(view), nearest_front_back(view, slice(0, k))
    want = np.stack([fb.d_front, fb.d_back, fb.v_front, fb.v_back, fb.a_front, lane.d_front, lane.d_back], axis=1)
    assert np.array_equal(front_back, want, equal_nan=True)
    _, _, _, rule, _ = observe(fleet, now, params(arrival_filter), paper=False)
    assert np.array_equal(rule, reservation_rule(view_fleet, now, W, R, view)[view_fleet.active])


def test_observe_on_an_empty_fleet():
    k, egos, state, rule, _ = observe(Fleet.empty(2, 4), 0.0, params())
    assert k == 0 and egos.shape == (3, 0) and state.shape == (0, 24) and rule.shape == (0,)


def copy_of(fleet: Fleet) -> Fleet:
    return Fleet(**{name: getattr(fleet, name).copy() for name in Fleet.__dataclass_fields__})


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1), near_centre=st.booleans())
def test_advance_equals_kinematics_collisions_and_exits(seed, near_centre):
    """advance against World's numpy update (_act's Eq. 1 and jerk, then _collide_and_exit) on the used slots."""
    fleet, now = scene(seed, near_centre)
    rng = np.random.default_rng(seed + 1)
    k = fleet.used_slots()
    egos = np.array(np.nonzero(fleet.active), dtype=np.int64).reshape(3, -1)
    action = rng.uniform(-5, 5, egos.shape[1])
    odd = rng.random(action.size) < 0.1
    action[odd] = rng.choice([np.nan, np.inf, -np.inf], size=odd.sum())

    ref = copy_of(fleet).view(k)
    tally_ref, tally = Tally.zeros(fleet.active.shape[0]), Tally.zeros(fleet.active.shape[0])
    full_action = np.zeros(ref.active.shape)
    full_action[ref.active] = action
    position, velocity, acceleration, command = kinematics(ref.position, ref.velocity, full_action, W)
    jerk = jerk_squared(acceleration, ref.acceleration, W.dt)
    for name, value in (("position", position), ("velocity", velocity), ("acceleration", acceleration), ("last_action", command)):
        np.copyto(getattr(ref, name), value, where=ref.active)
    ref.jerk_sq_sum += np.where(ref.active, jerk, 0.0)
    ref.steps += ref.active
    hit = colliding(ref, W)
    count_new_collisions(tally_ref, hit & ~ref.collided)
    ref.collided |= hit
    exiting = ref.active & (ref.position < W.exit_position)
    count_exits(tally_ref, exiting, now - ref.arrival_time, ref.jerk_sq_sum, ref.steps, W.road_length)
    ref.active &= ~exiting
    ref.plan_time[exiting] = np.nan

    exited = np.ones(fleet.active.shape, dtype=bool)  # stale flags must be cleared
    kernels.advance(
        fleet.active, fleet.position, fleet.velocity, fleet.acceleration, fleet.last_action, fleet.steps, fleet.jerk_sq_sum,
        fleet.collided, fleet.arrival_time, fleet.plan_time, egos, action, k, now, kernels.world_params(CFG),
        tally.collided, tally.completed, tally.velocity_sum, tally.jerk_sum_sum, tally.jerk_per_step_sum, exited,
    )  # fmt: skip
    for name in Fleet.__dataclass_fields__:
        assert np.array_equal(getattr(fleet.view(k), name), getattr(ref, name), equal_nan=True), name
    assert np.array_equal(exited[:, :, :k], exiting) and not exited[:, :, k:].any()
    for name in Tally.__dataclass_fields__:
        assert np.array_equal(getattr(tally, name), getattr(tally_ref, name)), name


@settings(max_examples=80, deadline=None)
@given(seed=st.integers(0, 2**32 - 1))
def test_plan_slot_equals_plan_slots(seed):
    fleet, now = scene(seed)
    rng = np.random.default_rng(seed)
    if rng.random() < 0.5:  # bookings on the slot grid, so that candidates sit exactly at the separation
        fleet.plan_time[:] = now + np.round((fleet.plan_time - now) / R.slot_separation) * R.slot_separation
    b_n = fleet.active.shape[0]
    bs, lanes = np.repeat(np.arange(b_n), 4), np.tile(np.arange(4), b_n)
    time, feasible = plan_slots(fleet, bs, lanes, now, W, R)
    p = kernels.world_params(CFG)
    for i in range(bs.size):
        assert kernels.plan_slot(fleet.plan_time, bs[i], lanes[i], now, p) == (time[i], feasible[i])


def test_pairwise_sum_is_numpys_sum():
    rng = np.random.default_rng(0)
    for n in (1, 7, 8, 9, 64, 127, 128, 129, 300, 1000, 4099):
        values = rng.uniform(0, 1e3, n) * 10.0 ** rng.integers(-8, 8, n)
        assert kernels._pairwise_sum(values) == values.sum(), n


def run_both(steps: int, densities, seeds, capacity: int = 16, record: bool = False, mode: str = "rule", **overrides):
    cfg = load_config(overrides=overrides)
    worlds = [World(cfg, densities, seed=seeds, capacity=capacity, record_trajectory=record, engine=e) for e in ("numpy", "compiled")]
    model = (lambda s: np.tanh(s[:, 4] / 50.0 - s[:, 1] / 13.0) * 3.0) if mode != "rule" else None  # noqa: E731
    for _ in range(steps):
        a, b = (w.step(mode, model, want_experience=True) for w in worlds)
        assert (a is None) == (b is None)
        if a is not None:
            for field in ("intersection", "vehicle_id", "state", "rule_action", "model_action"):
                x, y = getattr(a, field), getattr(b, field)
                assert (x is None and y is None) or np.array_equal(x, y), field
    return worlds


@pytest.mark.parametrize(
    "overrides,mode",
    [
        ({}, "rule"),
        ({}, "model+rule"),
        ({"rule.variant": "paper"}, "rule"),
        ({"rule.variant": "paper", "rule.arrival_time_filter": 0.5}, "model"),
    ],
)
def test_compiled_world_equals_the_numpy_world(overrides, mode):
    """Every experience, every fleet field and every metric, bit for bit; a small capacity makes it grow."""
    slow, fast = run_both(600, [300.0, 2100.0, 1500.0], [3, 4, 5], capacity=2, mode=mode, **overrides)
    assert fast.fleet.capacity == slow.fleet.capacity > 2
    for name in Fleet.__dataclass_fields__:
        assert np.array_equal(getattr(slow.fleet, name), getattr(fast.fleet, name), equal_nan=True), name
    assert slow.metrics() == fast.metrics() and slow.vehicle_steps == fast.vehicle_steps


def test_compiled_trajectory_equals_the_numpy_trajectory():
    slow, fast = run_both(400, [2100.0, 900.0], [1, 2], record=True)
    assert np.array_equal(np.concatenate(slow.trajectory), np.concatenate(fast.trajectory))
    assert slow.vehicle_records() == fast.vehicle_records()


def test_unknown_engine_is_rejected():
    with pytest.raises(ValueError, match="unknown engine"):
        World(CFG, [900.0], engine="gpu")
