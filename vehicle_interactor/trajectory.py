"""Trajectory export (CSV) and an independent recomputation of every metric from it.

`FILE` gets one row per controlled vehicle per step, header
``time,vehicle_id,lane,position,x,y,speed,acceleration`` (lane 0..3 = N->S, S->N, E->W, W->E; position
= signed distance to the centre, decreasing; x, y in metres, centre at 0,0; acceleration = effective,
as in Eq. 1). The mean velocity counts the wait to enter, which a trajectory cannot show, so a sidecar
``FILE.vehicles.csv`` lists per vehicle ``vehicle_id,lane,arrival_time,entry_time,exit_time,collided``.
"""

from __future__ import annotations

import csv
from pathlib import Path

import numpy as np

from common.config import WorldParams

TRAJECTORY_HEADER = ("time", "vehicle_id", "lane", "position", "x", "y", "speed", "acceleration")
VEHICLES_HEADER = ("vehicle_id", "lane", "arrival_time", "entry_time", "exit_time", "collided")


def vehicles_path(path: str | Path) -> Path:
    return Path(f"{path}.vehicles.csv")


def write_trajectory(path: str | Path, rows: list[np.ndarray], vehicles: list[tuple], intersection: int = 0) -> int:
    """Write one intersection's rows (World.trajectory) and vehicle records; returns rows written."""
    table = np.concatenate(rows) if rows else np.zeros((0, 9))
    table = table[table[:, 1] == intersection]
    with open(path, "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(TRAJECTORY_HEADER)
        for r in table:
            out.writerow([f"{r[0]:.1f}", int(r[2]), int(r[3]), *(f"{v:.6f}" for v in r[4:])])
    with open(vehicles_path(path), "w", newline="") as fh:
        out = csv.writer(fh)
        out.writerow(VEHICLES_HEADER)
        for b, vid, lane, arrival, entry, collided, exit_time in sorted(vehicles, key=lambda v: v[1]):
            if b == intersection:
                out.writerow([vid, lane, f"{arrival:.6f}", f"{entry:.1f}", "" if exit_time is None else f"{exit_time:.1f}", int(collided)])
    return len(table)


def metrics_from_trajectory(path: str | Path, world: WorldParams) -> dict[str, float]:
    """Recompute vehicles, collisions, mean velocity and both discomforts from the CSV files alone."""
    traj = np.genfromtxt(path, delimiter=",", names=True, dtype=float)
    traj = np.atleast_1d(traj)
    veh = np.atleast_1d(np.genfromtxt(vehicles_path(path), delimiter=",", names=True, dtype=float))
    collided: set[int] = set()
    step_key = np.round(traj["time"] / world.dt).astype(np.int64)
    for t in np.unique(step_key):  # brute force, pair by pair, at every step
        at = traj[step_key == t]
        for i in range(len(at)):
            for j in range(i + 1, len(at)):
                if np.hypot(at["x"][i] - at["x"][j], at["y"][i] - at["y"][j]) < world.collision_distance:
                    collided.update((int(at["vehicle_id"][i]), int(at["vehicle_id"][j])))
    done = veh[~np.isnan(veh["exit_time"])] if len(veh) else veh
    velocities, sums, per_step = [], [], []
    for v in done:
        rows = traj[traj["vehicle_id"] == v["vehicle_id"]]
        rows = rows[np.argsort(rows["time"])]
        jerk = np.diff(np.concatenate([[0.0], rows["acceleration"]])) / world.dt
        sums.append(float((jerk**2).sum()))
        per_step.append(sums[-1] / len(rows))
        velocities.append(world.road_length / (v["exit_time"] - v["arrival_time"]))
    n = len(veh)
    return {
        "vehicles": n,
        "completed": len(done),
        "collided": len(collided),
        "collision_ratio": len(collided) / n if n else 0.0,
        "mean_velocity": float(np.mean(velocities)) if velocities else 0.0,
        "discomfort_sum": float(np.mean(sums)) if sums else 0.0,
        "discomfort_per_step": float(np.mean(per_step)) if per_step else 0.0,
    }
