"""Kinematics (paper Eq. 1) and collision detection, vectorized over the whole batch."""

from __future__ import annotations

import numpy as np

from common.config import WorldParams
from vehicle_interactor.fleet import Fleet
from vehicle_interactor.geometry import FIRST_CROSS, lane_xy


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
    """(B, 4, K) bool: vehicles whose centre is within collision_distance of another vehicle's centre.

    Only two kinds of pair can be that close: two vehicles of one lane, and two vehicles of
    perpendicular lanes both near the conflict point they share, where the distance is
    sqrt(d_i² + d_k²) from their distances d to that point (opposite lanes are 2·offset apart).
    """
    d2 = world.collision_distance**2
    p, active = fleet.position, fleet.active
    k = p.shape[2]
    pair = active[..., :, None] & active[..., None, :]
    same = ((p[..., :, None] - p[..., None, :]) ** 2 < d2) & pair & ~np.eye(k, dtype=bool)
    hit = same.any(axis=3)
    o = world.conflict_offset
    # every lane's first conflict point, against the lane that meets it there (at its −offset)
    d_lane, d_other = p - o, p[:, FIRST_CROSS] + o
    close = (d_lane[..., :, None] ** 2 + d_other[..., None, :] ** 2 < d2) & active[..., :, None] & active[:, FIRST_CROSS, None, :]
    hit |= close.any(axis=3)
    hit[:, FIRST_CROSS] |= close.any(axis=2)  # FIRST_CROSS is a permutation: no lane is written twice
    return hit


def nearest_distance(fleet: Fleet, world: WorldParams) -> np.ndarray:
    """(B, 4, K): centre-to-centre distance (m) from each active vehicle to the nearest other active
    vehicle of its intersection, in the plane (`vehicle_xy`); inf for inactive slots or alone. A
    reward's proximity term reads it (`colliding` above is the exact, cheaper test the world uses)."""
    x, y = vehicle_xy(fleet, world)
    b = fleet.active.shape[0]
    x, y, active = x.reshape(b, -1), y.reshape(b, -1), fleet.active.reshape(b, -1)
    d = np.hypot(x[:, :, None] - x[:, None, :], y[:, :, None] - y[:, None, :])
    d = np.where(active[:, :, None] & active[:, None, :], d, np.inf)
    i = np.arange(d.shape[1])
    d[:, i, i] = np.inf
    return np.where(active, d.min(axis=2, initial=np.inf), np.inf).reshape(fleet.active.shape)
