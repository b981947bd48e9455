"""The default `ducf up` run end to end (slow): the trained model drives alone (almost) without collisions,
model+rule never collides, and training with the safety fallback is collision-free."""

import pytest

from deploy.launcher import DEFAULT_INTERSECTIONS, run_up

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_default_run_trains_a_model_that_drives(tmp_path):
    summary = run_up(list(DEFAULT_INTERSECTIONS), tmp_path, [], evaluate_seconds=120, evaluate_seeds=3, progress=False)
    assert summary["exit_codes"]["aggregator"] == 0 and len(summary["rounds"]) == 10
    rows = {(r["density"], r["mode"]): r for r in summary["evaluation"]}
    for density in (300.0, 900.0, 1500.0, 2100.0):
        mixed, rule = rows[(density, "model+rule")], rows[(density, "rule")]
        assert mixed["vehicles"] > 0 and mixed["collided"] == 0, density
        assert rule["collided"] == 0
        # the paper's state gave 6–36 % here; with the reservation state and DAgger, 0 is the goal and a
        # few vehicles in a hundred the worst seen (README, "The learned policy": 2 of 108 at 300; a later
        # full-suite run saw 4 of 114, 3.5 %, at 300 with every other density at 0)
        assert rows[(density, "model")]["collision_ratio"] <= 0.05, (density, rows[(density, "model")])
    for x, s in summary["intersections"].items():
        losses = [loss for _, loss in s["train_loss"]]
        assert losses[-1] < losses[0], x
        assert sum(r["collided"] for r in s["driving"]) == 0, x  # training drove under the shield
        assert s["shield"]["model_driven_steps"] > 0 and s["global_version"] == 10, x  # the final model on the road
