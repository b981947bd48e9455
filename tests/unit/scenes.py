"""Hand-made and random fleets for the unit tests."""

from __future__ import annotations

import numpy as np

from vehicle_interactor.fleet import Fleet


def fleet_from(vehicles: list[tuple[int, float, float]], capacity: int = 8, batch: int = 1) -> Fleet:
    """A one-intersection fleet from (lane, position, velocity) triples."""
    fleet = Fleet.empty(batch, capacity)
    used = [0, 0, 0, 0]
    for vid, (lane, pos, vel) in enumerate(vehicles):
        slot = used[lane]
        used[lane] += 1
        fleet.active[0, lane, slot] = True
        fleet.position[0, lane, slot] = pos
        fleet.velocity[0, lane, slot] = vel
        fleet.vehicle_id[0, lane, slot] = vid
    return fleet


def random_fleet(rng: np.random.Generator, batch: int = 2, capacity: int = 6, p_active: float = 0.6) -> Fleet:
    fleet = Fleet.empty(batch, capacity)
    shape = fleet.active.shape
    fleet.active[:] = rng.random(shape) < p_active
    fleet.position[:] = rng.uniform(-5, 150, shape)
    fleet.velocity[:] = rng.uniform(6, 13, shape)
    fleet.acceleration[:] = rng.uniform(-3, 3, shape)
    fleet.last_action[:] = rng.uniform(-3, 3, shape)
    fleet.vehicle_id[:] = np.arange(np.prod(shape)).reshape(shape)
    return fleet
