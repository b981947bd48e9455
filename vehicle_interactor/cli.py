"""`ducf vehicle`: the vehicle interactor daemon of one intersection."""

from __future__ import annotations

from common.runtime import intersection_daemon


def _build(cfg, bus, stop, intersection: str, density: float):
    from vehicle_interactor.daemon import VehicleInteractor

    return VehicleInteractor(cfg, bus, intersection, density, stop)


vehicle = intersection_daemon(
    "vehicle", "Simulate one intersection; every vehicle uploads its experience to the edge trainer.", _build, allow_zero_density=True, model_key="vehicle.model_file"
)
