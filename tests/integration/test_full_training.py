"""The default `ducf up` run end to end (slow): the trained model driving model+rule never collides."""

import pytest

from deploy.launcher import DEFAULT_INTERSECTIONS, run_up

pytestmark = [pytest.mark.integration, pytest.mark.slow]


def test_default_run_trains_a_collision_free_model_plus_rule(tmp_path):
    summary = run_up(list(DEFAULT_INTERSECTIONS), tmp_path, [], evaluate_seconds=120, evaluate_seeds=3, progress=False)
    assert summary["exit_codes"]["aggregator"] == 0 and len(summary["rounds"]) == 10
    rows = {(r["density"], r["mode"]): r for r in summary["evaluation"]}
    for density in (300.0, 900.0, 1500.0, 2100.0):
        mixed, rule = rows[(density, "model+rule")], rows[(density, "rule")]
        assert mixed["vehicles"] > 0 and mixed["collided"] == 0, density
        assert rule["collided"] == 0
    for x, s in summary["intersections"].items():
        losses = [loss for _, loss in s["train_loss"]]
        assert losses[-1] < losses[0], x
