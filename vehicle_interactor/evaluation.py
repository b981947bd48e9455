"""A model driven on held-out seeds beside the rule: the figures `ducf eval`, the experiments and the RL
benchmark report. It lives next to the world because only this tier simulates vehicles; deploy and
experiments call it, and none of them builds a World for evaluation itself (docs/ARCHITECTURE.md,
"Layers")."""

from __future__ import annotations

import logging

import numpy as np

from common.policy import NumpyPolicy
from common.runtime import event

log = logging.getLogger("ducf.eval")

EVAL_MODES = ("rule", "model+rule", "model")
HELD_OUT_SEED = 101  # evaluation seeds 101, 102, …: no training run uses them (vehicles seed vehicle.seed·100003 + episode)


def evaluate(cfg, weights, densities: list[float], seconds: float, seeds: int,
             modes: tuple[str, ...] = EVAL_MODES, backend: str = "ducf") -> list[dict]:
    """Drive a model in each mode at each density on held-out seeds (run as one batch), beside the rule;
    ``backend="sumo"`` moves the vehicles in SUMO instead (vehicle_interactor.sumo_backend, same seeds)."""
    from vehicle_interactor.world import World  # the World (and numba with it) loads only when something is evaluated

    policy = NumpyPolicy(weights, hidden=cfg.learning.hidden)
    held_out = list(range(HELD_OUT_SEED, HELD_OUT_SEED + seeds))
    rows = []
    for density in densities:
        for mode in modes:
            if backend == "sumo":
                from vehicle_interactor.sumo_backend import run_sumo

                runs, _ = run_sumo(cfg, [density] * seeds, held_out, seconds, mode, policy)
            else:
                runs = World(cfg, [density] * seeds, seed=held_out).run(seconds, mode=mode, model=policy)
            row = {"density": density, "mode": mode, "seeds": seeds, "seconds": seconds,
                   "vehicles": int(sum(r["vehicles"] for r in runs)), "collided": int(sum(r["collided"] for r in runs))}
            if backend == "sumo":
                row["backend"] = backend
                row["sumo_collided"] = int(sum(r["sumo_collided"] for r in runs))
            for key in ("collision_ratio", "mean_velocity", "discomfort_per_step", "discomfort_sum"):
                row[key] = float(np.mean([r[key] for r in runs]))
            rows.append(row)
            event(log, "evaluated", **row)
    return rows
