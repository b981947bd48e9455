"""Does the safety fallback keep training collision-free whatever the model? (docs/DESIGN-CHOICES.md)

    python -m experiments.shield_check [--model runs/up/global_model.ducf] [--seconds 300]

Drives mode `dagger` with the whole fleet given to the model (share 1) at 3 × 2100 and 3 × 900 veh/lane/h,
for an untrained model, the given model, and the given model with Gaussian noise on every weight
(σ = 0.3 and 1: a badly trained one), each with the full shield and with its deviation bound switched off.
Prints collisions per intersection and the share of steps the rule took over.
"""

from __future__ import annotations

import argparse

import numpy as np

from common.codec import wire_to_arrays
from common.config import load_config
from common.model_file import read_model_file
from common.policy import NumpyPolicy, initial_arrays


def drive(arrays, seconds: float, sets: dict) -> tuple[list[int], float]:
    from vehicle_interactor import World

    world = World(load_config(None, sets), [2100.0] * 3 + [900.0] * 3, seed=list(range(70, 76)))
    policy = NumpyPolicy(arrays)
    for _ in range(int(round(seconds / world.world_params.dt))):
        world.step("dagger", policy, model_share=1.0)
    driven, _, take_overs = world.shield_stats
    return [m["collided"] for m in world.metrics()], take_overs / max(driven, 1)


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--model", default="runs/up/global_model.ducf")
    parser.add_argument("--seconds", type=float, default=300.0)
    args = parser.parse_args()
    trained = wire_to_arrays(read_model_file(args.model))
    rng = np.random.default_rng(0)
    models = {"untrained": initial_arrays(1), "trained": trained}
    for sigma in (0.3, 1.0):
        models[f"trained + N(0, {sigma})"] = {k: v + rng.normal(0, sigma, v.shape).astype(np.float32) for k, v in trained.items()}
    variants = {"full shield": {}, "no deviation bound": {"rule.shield_max_deviation": 1e9}}
    print(f"{'model':<24}{'shield':<22}{'collided at 2100 ×3, 900 ×3':<30}{'take-overs':>10}")
    for name, arrays in models.items():
        for variant, sets in variants.items():
            collided, share = drive(arrays, args.seconds, sets)
            print(f"{name:<24}{variant:<22}{str(collided):<30}{share:>10.1%}", flush=True)


if __name__ == "__main__":
    main()
