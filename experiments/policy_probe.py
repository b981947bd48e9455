"""Why the model alone collided, measured offline (issue 9): the paper's state against the reservation state.

    python -m experiments.policy_probe [--seconds 300] [--out runs/policy_probe]

For each state layout (`state.features` = paper, reservation): rule-driven experience at 300/900/1500/2100
veh/lane/h; how predictable the expert is from the state (the spread of the rule's action among
near-identical states); the paper's 64-64 network fitted offline; the model alone on held-out seeds; how
its error to the rule grows along the approach; then two DAgger rounds (the model drives, every visited
state labelled by the rule) and the model alone again. One JSON file and one line per figure.
"""

from __future__ import annotations

import argparse
import json
import logging
from pathlib import Path

import numpy as np

from common.config import load_config
from common.policy import NumpyPolicy
from common.runtime import event, setup_logging
from common.state_layout import FEATURE_SCALE
from vehicle_interactor import evaluate

log = logging.getLogger("ducf.experiments.policy_probe")
DENSITIES = [300.0, 900.0, 1500.0, 2100.0]


def collect(cfg, seconds: float, seed: int, policy=None):
    """(states, rule actions, vehicle keys, per-intersection metrics, mean |model − rule| per 25 m travelled)."""
    from vehicle_interactor import World

    world = World(cfg, DENSITIES, seed=seed)
    states, actions, vehicles, errors, travelled = [], [], [], [], []
    for _ in range(int(round(seconds / cfg.world.dt))):
        exp = world.step("model" if policy else "rule", policy, want_experience=True)
        if exp is None or not exp.state.shape[0]:
            continue
        states.append(exp.state)
        actions.append(exp.rule_action.astype(np.float32))
        vehicles.append(exp.intersection.astype(np.int64) * 10**9 + exp.vehicle_id)
        if policy is not None:
            errors.append(np.abs(exp.model_action - exp.rule_action))
            travelled.append(cfg.world.lane_length - exp.state[:, 0])  # ego position counts down from the entry
    growth = None
    if errors:
        err, dist = np.concatenate(errors), np.concatenate(travelled)
        growth = [float(err[(dist >= d) & (dist < d + 25)].mean()) for d in range(0, 175, 25)]
    return np.concatenate(states), np.concatenate(actions), np.concatenate(vehicles), world.metrics(), growth


def action_spread(states: np.ndarray, actions: np.ndarray, vehicles: np.ndarray, queries: int = 2000, seed: int = 0) -> dict:
    """How far the rule's action differs between a state on the final 40 m before the conflict zone and
    the nearest state of *another* vehicle (scaled Euclidean distance): large differences between
    near-identical states are what no network of the state can learn."""
    rng = np.random.default_rng(seed)
    x = states / FEATURE_SCALE
    approach = np.nonzero((states[:, 0] > 5.0) & (states[:, 0] < 45.0))[0]
    pick = rng.choice(approach, size=min(queries, len(approach)), replace=False)
    nearest, spread = [], []
    for i in pick:
        d = np.sqrt(((x - x[i]) ** 2).sum(axis=1))
        d[vehicles == vehicles[i]] = np.inf
        j = int(np.argmin(d))
        nearest.append(d[j])
        spread.append(abs(float(actions[j] - actions[i])))
    nearest, spread = np.asarray(nearest), np.asarray(spread)
    return {"median_distance": float(np.median(nearest)), "median_spread": float(np.median(spread)),
            "p90_spread": float(np.quantile(spread, 0.9)), "share_over_1": float(np.mean(spread > 1.0))}


def fit(trainer, states, actions, epochs: int, rng) -> float:
    for _ in range(epochs):
        order = rng.permutation(len(states))
        for i in range(0, len(order) - 255, 256):
            idx = order[i:i + 256]
            trainer.train_step(states[idx], actions[idx])
    return trainer.evaluate(states[:20000], actions[:20000])


def model_alone(cfg, trainer, eval_seconds: float) -> list[dict]:
    rows = evaluate(cfg, trainer.arrays(), DENSITIES, eval_seconds, 3, modes=("model",))
    return [{k: r[k] for k in ("density", "vehicles", "collided", "discomfort_per_step", "mean_velocity")} for r in rows]


def probe(features: str, seconds: float, eval_seconds: float, dagger_rounds: int) -> dict:
    import torch

    from edge_trainer import ImitationTrainer

    torch.set_num_threads(1)
    cfg = load_config(None, {"state.features": features})
    states, actions, vehicles, _, _ = collect(cfg, seconds, seed=1)
    out = {"features": features, "samples": int(len(states)), "spread": action_spread(states, actions, vehicles)}
    trainer = ImitationTrainer(cfg.learning.model_copy(update={"total_steps": 10**6, "lr_final": cfg.learning.lr}), seed=0)
    rng = np.random.default_rng(0)
    out["rounds"] = []
    for r in range(dagger_rounds + 1):
        if r:  # DAgger: the model drives, the rule labels every state it visits
            policy = NumpyPolicy(trainer.arrays())
            s2, a2, _, metrics, growth = collect(cfg, seconds, seed=10 + r, policy=policy)
            states, actions = np.concatenate([states, s2]), np.concatenate([actions, a2])
            out["rounds"][-1]["error_by_25m"] = growth
            out["rounds"][-1]["collected_collisions"] = [m["collided"] for m in metrics]
        mse = fit(trainer, states, actions, 8 if r == 0 else 3, rng)
        row = {"dagger_round": r, "train_mse": mse, "samples": int(len(states)), "model_alone": model_alone(cfg, trainer, eval_seconds)}
        out["rounds"].append(row)
        event(log, "policy_probe", features=features, dagger_round=r, train_mse=round(mse, 5),
              collided=[x["collided"] for x in row["model_alone"]], vehicles=[x["vehicles"] for x in row["model_alone"]],
              discomfort=[round(x["discomfort_per_step"], 2) for x in row["model_alone"]])
    return out


def main() -> None:
    parser = argparse.ArgumentParser(description=__doc__, formatter_class=argparse.RawDescriptionHelpFormatter)
    parser.add_argument("--seconds", type=float, default=300.0, help="simulated seconds of experience per collection")
    parser.add_argument("--evaluate-seconds", type=float, default=120.0)
    parser.add_argument("--dagger-rounds", type=int, default=2)
    parser.add_argument("--out", type=Path, default=Path("runs/policy_probe"))
    args = parser.parse_args()
    setup_logging()
    results = [probe(f, args.seconds, args.evaluate_seconds, args.dagger_rounds) for f in ("paper", "reservation")]
    args.out.mkdir(parents=True, exist_ok=True)
    (args.out / "policy_probe.json").write_text(json.dumps(results, indent=1))
    print("spread: |Δ rule action| between a state 5–45 m from the centre and the nearest state of another vehicle")
    print(f"{'features':<12}{'spread':>8}{'round':>6}{'mse':>9}" + "".join(f"{'coll@' + str(int(d)):>11}" for d in DENSITIES)
          + f"{'disc':>7}")
    for res in results:
        for row in res["rounds"]:
            cells = "".join(f"{x['collided']:>5}/{x['vehicles']:<5}" for x in row["model_alone"])
            disc = np.mean([x["discomfort_per_step"] for x in row["model_alone"]])
            print(f"{res['features']:<12}{res['spread']['median_spread']:>8.3f}{row['dagger_round']:>6}{row['train_mse']:>9.4f}"
                  f"{cells}{disc:>7.2f}")
        sp = res["spread"]
        print(f"{res['features']}: spread median {sp['median_spread']:.3f}, p90 {sp['p90_spread']:.3f}, "
              f"share > 1 m/s² {sp['share_over_1']:.3f} (nearest-state distance median {sp['median_distance']:.3f})")
        growth = res["rounds"][0].get("error_by_25m")
        if growth:
            print(f"{res['features']}: mean |model − rule| per 25 m travelled from the entry (0–25 m, …, past the centre): "
                  + " ".join(f"{g:.3f}" for g in growth))
    print(f"wrote {args.out / 'policy_probe.json'}")


if __name__ == "__main__":
    main()
