"""Kinematics (paper Eq. 1) and collision detection, vectorized over the whole batch."""

from __future__ import annotations

import numpy as np

from common.config import WorldParams
from common.fleet import Fleet
from common.geometry import lane_xy


def kinematics(
    position: np.ndarray, velocity: np.ndarray, action: np.ndarray, world: WorldParams
) -> tuple[np.ndarray, np.ndarray, np.ndarray, np.ndarray]:
    """One step of Eq. 1 under the velocity and acceleration limits.

    The action is clipped to [a_min, a_max]; the velocity to [v_min, v_max]. The *effective*
    acceleration (what the velocity clip leaves of the action) drives both lines of Eq. 1, so position
    and velocity stay consistent. Returns (position, velocity, effective acceleration, clipped action).
    """
    command = np.clip(np.nan_to_num(action, nan=0.0), world.a_min, world.a_max)
    new_velocity = np.clip(velocity + command * world.dt, world.v_min, world.v_max)
    effective = (new_velocity - velocity) / world.dt
    new_position = position - velocity * world.dt - 0.5 * effective * world.dt**2
    return new_position, new_velocity, effective, command


def vehicle_xy(fleet: Fleet, world: WorldParams) -> tuple[np.ndarray, np.ndarray]:
    lane = np.arange(fleet.position.shape[1])[None, :, None]
    return lane_xy(np.broadcast_to(lane, fleet.position.shape), fleet.position, world.conflict_offset)


def colliding(fleet: Fleet, world: WorldParams) -> np.ndarray:
    """(B, 4, K) bool: vehicles whose centre is within collision_distance of another vehicle's centre."""
    b, lanes, k = fleet.position.shape
    x, y = vehicle_xy(fleet, world)
    x, y, active = x.reshape(b, -1), y.reshape(b, -1), fleet.active.reshape(b, -1)
    dist2 = (x[:, :, None] - x[:, None, :]) ** 2 + (y[:, :, None] - y[:, None, :]) ** 2
    close = (dist2 < world.collision_distance**2) & active[:, :, None] & active[:, None, :]
    np.einsum("bii->bi", close)[...] = False  # a vehicle does not collide with itself
    return close.any(axis=2).reshape(b, lanes, k)
