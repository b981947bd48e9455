"""Semantic validation: honest traffic always passes, each implausible value is named."""

from __future__ import annotations

import numpy as np
import pytest

from common.codec import weights_to_wire
from common.config import load_config
from common.messages import Clock, EdgeMetrics, LocalUpdate, RoundStart, Threshold
from common.policy import NumpyPolicy, expected_shapes, initial_arrays
from common.validation import (ROW_REASONS, Bounds, clock_problem, edge_metrics_problem, experience_row_problems,
                               local_update_problem, round_start_problem, threshold_problem)
from vehicle_interactor.world import World

CFG = load_config()
B = Bounds.from_config(CFG)
RUN = "0123456789abcdef"


@pytest.mark.parametrize("mode", ["rule", "model", "model+rule"])
def test_every_experience_the_world_makes_passes(mode):
    policy = NumpyPolicy(initial_arrays(3))
    world = World(CFG, [300, 2100], seed=[4, 5])
    rows = 0
    for _ in range(900):
        exp = world.step(mode, policy if mode != "rule" else None, want_experience=True)
        if exp is None or not exp.state.shape[0]:
            continue
        losses = (policy(exp.state) - exp.rule_action) ** 2
        problems = experience_row_problems(B, exp.state, exp.rule_action, np.full(len(losses), world.time), losses)
        assert (problems == -1).all(), [ROW_REASONS[p] for p in problems if p >= 0][:3]
        rows += len(losses)
    assert rows > 10_000


def test_each_row_problem_is_named():
    state = np.zeros((5, 24))
    state[0, 1] = 14.0  # ego faster than v_max
    actions = np.array([0.0, 3.5, 0.0, 0.0, 0.0])
    sim_times = np.array([1.0, 1.0, -1.0, 1.0, 1.0])
    losses = np.array([np.nan, 0.1, 0.1, 1e3, np.inf])
    names = [ROW_REASONS[p] if p >= 0 else None for p in experience_row_problems(B, state, actions, sim_times, losses)]
    assert names == ["state_out_of_range", "rule_action_out_of_range", "sim_time_out_of_range", "loss_out_of_range",
                     "loss_out_of_range"]
    assert (experience_row_problems(B, np.zeros((2, 24)), [0, 0], [0, 0], [np.nan, 0.2]) == -1).all()


def test_limits_follow_the_config():
    cfg = load_config(None, ["world.a_max=2.0", "limits.max_density=500"])
    b = Bounds.from_config(cfg)
    assert b.action_high == pytest.approx(2.0, abs=1e-2)
    update = LocalUpdate(run_id=RUN, round=0, intersection="A", weights=weights_to_wire({"w": np.zeros(2)}),
                         density=900.0, samples=1, train_loss=0.1, steps=1)
    assert local_update_problem(b, update, {"w": np.zeros(2)}) == "density_out_of_range"
    assert local_update_problem(B, update, {"w": np.zeros(2)}) is None


def test_message_problems():
    w = {n: np.zeros(s, np.float32) for n, s in expected_shapes(64).items()}
    wire = weights_to_wire(w)
    big = {**w, "out.bias": np.array([2e3], np.float32)}
    update = dict(run_id=RUN, round=1, intersection="A", weights=wire, density=300.0, samples=10, train_loss=0.1, steps=600)
    assert local_update_problem(B, LocalUpdate(**update), w) is None
    assert local_update_problem(B, LocalUpdate(**update), big) == "weights_out_of_range"
    for field, value, reason in (("density", 1e308, "density_out_of_range"), ("samples", 10**9, "samples_out_of_range"),
                                 ("steps", 601, "steps_out_of_range"), ("train_loss", 1e3, "loss_out_of_range"),
                                 ("round", 2**41, "count_out_of_range")):
        assert local_update_problem(B, LocalUpdate(**(update | {field: value})), w) == reason
    start = dict(run_id=RUN, round=1, weights=wire, deadline_s=60.0, strategy="density", global_version=1)
    assert round_start_problem(B, RoundStart(**start), w, {"density"}) is None
    assert round_start_problem(B, RoundStart(**(start | {"strategy": "evil"})), w, {"density"}) == "unknown_strategy"
    assert round_start_problem(B, RoundStart(**(start | {"deadline_s": 1e9})), w, {"density"}) == "deadline_out_of_range"
    assert round_start_problem(B, RoundStart(**(start | {"round": 10**15})), w, {"density"}) == "count_out_of_range"
    th = dict(intersection="A", threshold=0.1, model_version=1, trained_sim_time=10.0)
    assert threshold_problem(B, Threshold(**th)) is None
    assert threshold_problem(B, Threshold(**(th | {"threshold": 1e39}))) == "threshold_out_of_range"
    assert threshold_problem(B, Threshold(**(th | {"trained_sim_time": 1e300}))) == "sim_time_out_of_range"
    clock = dict(run_id=RUN, intersection="A", sim_time=10.0, generated=5, uploaded=5)
    assert clock_problem(B, Clock(**clock)) is None
    assert clock_problem(B, Clock(**(clock | {"sim_time": 1e300}))) == "sim_time_out_of_range"
    assert clock_problem(B, Clock(**(clock | {"uploaded": 6}))) == "uploaded_exceeds_generated"
    metrics = dict(intersection="A", episode=0, sim_time=60.0, vehicles=10, collided=0, collision_ratio=0.0,
                   mean_velocity=12.0, discomfort_sum=1.0, discomfort_per_step=1.0, waiting=0, generated=100,
                   uploaded=90, discarded=10, bytes_sent=1000)
    assert edge_metrics_problem(B, EdgeMetrics(**metrics)) is None
    assert edge_metrics_problem(B, EdgeMetrics(**(metrics | {"collided": 11}))) == "counts_inconsistent"
    assert edge_metrics_problem(B, EdgeMetrics(**(metrics | {"mean_velocity": 50.0}))) == "velocity_out_of_range"
