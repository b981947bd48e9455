"""Section V-B metrics per intersection: safety, efficiency, discomfort (docs/ARCHITECTURE.md, "World").

A :class:`Tally` holds running sums per intersection, updated by pure functions as vehicles enter,
collide and leave; :func:`summarize` turns it into the reported figures. Definitions:

* ``vehicles``: vehicles that entered the controlled zone; ``collided``: those in at least one
  collision (each counts once); ``collision_ratio`` = collided / vehicles (Eq. metric_safe).
* ``mean_velocity``: (1/N) Σ l_road / t_i over vehicles that completed the controlled path, with
  t_i from arrival (so any wait to enter counts) to the step it passed the last conflict point.
* ``discomfort_sum``: mean over completed vehicles of Σ_t j², j = Δa/T (the paper's text, Eq.
  metric_comf); ``discomfort_per_step``: mean of Σ_t j² / steps (the authors' code; the paper's values).
* ``waiting``: arrivals still queued at the entry.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

METRIC_NAMES = (
    "vehicles",
    "completed",
    "collided",
    "collision_ratio",
    "mean_velocity",
    "discomfort_sum",
    "discomfort_per_step",
    "waiting",
)


@dataclass
class Tally:
    vehicles: np.ndarray
    collided: np.ndarray
    completed: np.ndarray
    velocity_sum: np.ndarray
    jerk_sum_sum: np.ndarray
    jerk_per_step_sum: np.ndarray

    @classmethod
    def zeros(cls, batch: int) -> "Tally":
        z = lambda dtype: np.zeros(batch, dtype=dtype)  # noqa: E731
        return cls(z(np.int64), z(np.int64), z(np.int64), z(float), z(float), z(float))


def jerk_squared(new_acceleration: np.ndarray, old_acceleration: np.ndarray, dt: float) -> np.ndarray:
    """j² with j = Δa/T, per vehicle and step."""
    return ((new_acceleration - old_acceleration) / dt) ** 2


def count_entries(tally: Tally, per_intersection: np.ndarray) -> None:
    tally.vehicles += per_intersection


def count_new_collisions(tally: Tally, newly_collided: np.ndarray) -> None:
    """newly_collided: (B, …) bool of vehicles in their first collision."""
    tally.collided += newly_collided.reshape(newly_collided.shape[0], -1).sum(axis=1)


def count_exits(
    tally: Tally, exiting: np.ndarray, travel_time: np.ndarray, jerk_sq_sum: np.ndarray, steps: np.ndarray, road_length: float
) -> None:
    """Fold vehicles that just completed the controlled path into the tally (arrays (B, …))."""
    b = exiting.shape[0]
    flat = lambda a: np.where(exiting, a, 0.0).reshape(b, -1)  # noqa: E731
    with np.errstate(divide="ignore", invalid="ignore"):
        tally.completed += exiting.reshape(b, -1).sum(axis=1)
        tally.velocity_sum += flat(road_length / travel_time).sum(axis=1)
        tally.jerk_sum_sum += flat(jerk_sq_sum).sum(axis=1)
        tally.jerk_per_step_sum += flat(jerk_sq_sum / np.maximum(steps, 1)).sum(axis=1)


def summarize(tally: Tally, waiting: np.ndarray) -> list[dict[str, float]]:
    """The metrics of every intersection, in METRIC_NAMES order."""
    out = []
    for i in range(tally.vehicles.shape[0]):
        n, done = int(tally.vehicles[i]), int(tally.completed[i])
        out.append(
            {
                "vehicles": n,
                "completed": done,
                "collided": int(tally.collided[i]),
                "collision_ratio": tally.collided[i] / n if n else 0.0,
                "mean_velocity": tally.velocity_sum[i] / done if done else 0.0,
                "discomfort_sum": tally.jerk_sum_sum[i] / done if done else 0.0,
                "discomfort_per_step": tally.jerk_per_step_sum[i] / done if done else 0.0,
                "waiting": int(waiting[i]),
            }
        )
    return out
