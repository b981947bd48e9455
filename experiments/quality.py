"""How good a final global model is: shared by the reliability experiments (faults, poisoning)."""

from __future__ import annotations

import numpy as np

from common.codec import wire_to_arrays
from common.config import load_config
from common.policy import NumpyPolicy
from vehicle_interactor import World

HELD_OUT_SEED = 9_001  # no training run uses it


def imitation_mse(cfg, weights, densities, seconds: float = 60.0) -> float:
    """Mean (π(s) − a_rule)² over the states the rule visits at each density (a seed no training used)."""
    policy = NumpyPolicy(weights, hidden=cfg.learning.hidden)
    world = World(cfg, list(densities), seed=[HELD_OUT_SEED + i for i in range(len(densities))])
    errors = []
    for _ in range(int(seconds / cfg.world.dt)):
        exp = world.step("rule", want_experience=True)
        if exp is not None and exp.state.shape[0]:
            errors.append((policy(exp.state) - exp.rule_action) ** 2)
    return float(np.mean(np.concatenate(errors)))


def model_quality(summary: dict, final_weights, densities) -> dict:
    """The final model's imitation MSE and its `model+rule` driving in the run's evaluation, beside the rule's."""
    mixed = [r for r in summary["evaluation"] if r["mode"] == "model+rule"]
    rule = [r for r in summary["evaluation"] if r["mode"] == "rule"]
    return {
        "imitation_mse": imitation_mse(load_config(), wire_to_arrays(final_weights), densities),
        "model_rule_collided": int(sum(r["collided"] for r in mixed)),
        "model_rule_vehicles": int(sum(r["vehicles"] for r in mixed)),
        "model_rule_disc": float(np.mean([r["discomfort_per_step"] for r in mixed])),
        "rule_disc": float(np.mean([r["discomfort_per_step"] for r in rule])),
    }
