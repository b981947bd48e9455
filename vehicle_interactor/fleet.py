"""The vehicles of a batch of intersections as one struct of arrays.

Every per-vehicle field has shape (B, 4, K): intersection, lane, slot. A slot holds a vehicle while
`active`; slots of a lane are in no particular order (positions give the order). All pure functions of
DUCF (cyber-lane state, rule, metrics, collisions) read these arrays; the world owns their updates.
"""

from __future__ import annotations

from dataclasses import dataclass, fields

import numpy as np

from vehicle_interactor.geometry import N_LANES


@dataclass
class Fleet:
    active: np.ndarray  # bool: slot holds a controlled vehicle
    position: np.ndarray  # m, signed distance to the centre, decreasing
    velocity: np.ndarray  # m/s
    acceleration: np.ndarray  # m/s², effective (after velocity clipping) over the last step
    last_action: np.ndarray  # m/s², the commanded action of the last step (clipped to [a_min, a_max])
    vehicle_id: np.ndarray  # int64, unique per intersection, in arrival order
    arrival_time: np.ndarray  # s, when it arrived (joined the entry queue)
    entry_time: np.ndarray  # s, when it entered the controlled zone
    steps: np.ndarray  # int64, controlled steps so far
    jerk_sq_sum: np.ndarray  # Σ_t j² over its steps, j = Δa/T
    collided: np.ndarray  # bool, in a collision at least once
    plan_time: np.ndarray  # s, reserved time at its first conflict point (default rule; NaN if none)

    @classmethod
    def empty(cls, batch: int, capacity: int) -> "Fleet":
        shape = (batch, N_LANES, capacity)
        kinds = {"active": bool, "collided": bool, "vehicle_id": np.int64, "steps": np.int64}
        arrays = {}
        for f in fields(cls):
            dtype = kinds.get(f.name, np.float64)
            fill = np.nan if f.name == "plan_time" else 0
            arrays[f.name] = np.full(shape, fill, dtype=dtype)
        return cls(**arrays)

    @property
    def capacity(self) -> int:
        return self.active.shape[2]

    def grown(self, capacity: int) -> "Fleet":
        """A copy with more slots per lane (new slots inactive)."""
        bigger = Fleet.empty(self.active.shape[0], capacity)
        for f in fields(self):
            getattr(bigger, f.name)[:, :, : self.capacity] = getattr(self, f.name)
        return bigger

    def view(self, k: int) -> "Fleet":
        """The first k slots of every lane (views, not copies): hot paths work on the used slots only."""
        return Fleet(**{f.name: getattr(self, f.name)[:, :, :k] for f in fields(self)})

    def used_slots(self) -> int:
        """1 + the highest active slot index over the batch (0 when empty)."""
        any_active = self.active.any(axis=(0, 1))
        return int(any_active.nonzero()[0][-1]) + 1 if any_active.any() else 0
