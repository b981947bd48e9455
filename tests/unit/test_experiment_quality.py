"""The reliability experiments' model score: imitation MSE on held-out rule experience, model+rule driving."""

from __future__ import annotations

import numpy as np
import pytest

from common.codec import weights_to_wire
from common.policy import initial_arrays
from experiments.quality import model_quality


def test_model_quality_sums_the_evaluation_and_scores_imitation():
    rows = [{"mode": "model+rule", "collided": c, "vehicles": 100, "discomfort_per_step": d} for c, d in ((0, 1.0), (2, 2.0))]
    rows += [{"mode": "rule", "collided": 0, "vehicles": 100, "discomfort_per_step": 1.5}]
    q = model_quality({"evaluation": rows}, weights_to_wire(initial_arrays(0)), [300.0, 2100.0])
    assert (q["model_rule_collided"], q["model_rule_vehicles"]) == (2, 200)
    assert q["model_rule_disc"] == pytest.approx(1.5) and q["rule_disc"] == pytest.approx(1.5)
    assert np.isfinite(q["imitation_mse"]) and q["imitation_mse"] > 0.01  # an untrained model imitates badly
    zero = {n: np.zeros_like(a) for n, a in initial_arrays(0).items()}  # π ≡ 0: the MSE is E[a_rule²]
    assert model_quality({"evaluation": rows}, weights_to_wire(zero), [300.0])["imitation_mse"] > 0
