"""Pydantic schemas of every DUCF payload (docs/ARCHITECTURE.md, "Wire").

Each message carries ``schema_version`` and a ``kind`` literal so a receiver can dispatch and refuse
what it does not understand before touching the fields. All floats must be finite: a NaN that got
onto the wire would silently poison a store, a threshold or an aggregate. Weights are float32 bytes
with a checksum (:class:`WireWeights`), never pickle.
"""

from __future__ import annotations

import hashlib
import math
from typing import Annotated, Literal

import numpy as np
from pydantic import AfterValidator, BaseModel, ConfigDict, Field, model_validator

from common.keys import check_id
from common.state_layout import (DEFAULT_FEATURES, EXPERIENCE_MARKER, EXPERIENCE_RECORD, EXPERIENCE_VALUES,  # noqa: F401
                                 EXPERIENCE_WIRE_VERSIONS, RESERVATION_HORIZON_S, STATE_DIM, StateFeatures,
                                 experience_records)

SCHEMA_VERSION = 2  # 2: run ids on clocks and rounds (a fleet mixing versions is refused by the codec)
_F32 = np.dtype("<f4")


class _Wire(BaseModel):
    model_config = ConfigDict(extra="forbid", frozen=True, allow_inf_nan=False)


# ---------------------------------------------------------------------------------------- weights

def weights_checksum(tensors: dict[str, "WireTensor"]) -> str:
    """sha256 hex over ``name\\0shape\\0data`` of every tensor in sorted name order."""
    digest = hashlib.sha256()
    for name in sorted(tensors):
        tensor = tensors[name]
        digest.update(name.encode() + b"\0" + ",".join(map(str, tensor.shape)).encode() + b"\0")
        digest.update(tensor.data)
    return digest.hexdigest()


class WireTensor(_Wire):
    """One float32 tensor as little-endian bytes; the data length must match the shape."""

    shape: tuple[Annotated[int, Field(ge=0)], ...] = Field(max_length=8)
    dtype: str = "float32"
    data: bytes = Field(strict=True)

    @model_validator(mode="after")
    def _check(self) -> "WireTensor":
        if self.dtype != "float32":
            raise ValueError(f"weight dtype {self.dtype!r} is not supported (only float32)")
        expected = math.prod(self.shape) * _F32.itemsize
        if len(self.data) != expected:
            raise ValueError(f"weight data has {len(self.data)} bytes, shape {list(self.shape)} needs {expected}")
        if not np.isfinite(np.frombuffer(self.data, dtype=_F32)).all():
            raise ValueError("weights contain NaN or inf")
        return self


class WireWeights(_Wire):
    """Named float32 tensors plus a checksum over names, shapes and data (see :func:`weights_checksum`)."""

    tensors: dict[Annotated[str, Field(min_length=1, max_length=200)], WireTensor]
    checksum: str

    @model_validator(mode="after")
    def _check_sum(self) -> "WireWeights":
        if weights_checksum(self.tensors) != self.checksum:
            raise ValueError("weight checksum mismatch")
        return self


# ------------------------------------------------------------------------------- field helpers

IntersectionId = Annotated[str, AfterValidator(lambda v: check_id(v, "intersection id"))]
VehicleId = Annotated[str, AfterValidator(lambda v: check_id(v, "vehicle id"))]
NonNeg = Annotated[float, Field(ge=0)]
RunId = Annotated[str, Field(pattern=r"^[0-9a-f]{16}$")]  # one process run (a VI) or one aggregator run (rounds)
Count = Annotated[int, Field(ge=0)]


# ------------------------------------------------------------------------------------ messages

# The experience record, its columns and the state it carries are common.state_layout's (re-exported here).


class ExperienceBatch(_Wire):
    """The optional batched mode: every uploaded experience of one interactor step in one message."""

    schema_version: Literal[2] = SCHEMA_VERSION
    kind: Literal["experience_batch"] = "experience_batch"
    intersection: IntersectionId
    vehicle_ids: tuple[VehicleId, ...] = Field(max_length=100_000)
    records: bytes = Field(strict=True)  # len(vehicle_ids) × EXPERIENCE_RECORD

    @model_validator(mode="after")
    def _same_lengths(self) -> "ExperienceBatch":
        if len(self.records) != len(self.vehicle_ids) * EXPERIENCE_RECORD.itemsize:
            raise ValueError(f"records hold {len(self.records)} bytes, {len(self.vehicle_ids)} vehicles need "
                             f"{len(self.vehicle_ids) * EXPERIENCE_RECORD.itemsize}")
        return self


class EdgeModel(_Wire):
    schema_version: Literal[2] = SCHEMA_VERSION
    kind: Literal["edge_model"] = "edge_model"
    intersection: IntersectionId
    version: Count
    global_version: Count = 0  # the global model these weights start from (or are): vehicles drive the newest
    weights: WireWeights
    state_features: StateFeatures = DEFAULT_FEATURES  # the state layout the weights read
    signature: bytes | None = Field(None, min_length=64, max_length=64)  # Ed25519 of the signer (common/signing.py)


class Threshold(_Wire):
    """Loss threshold Th of Eq. 13 (None: upload everything) for vehicles of one intersection. It carries
    Th alone, not the share p it was computed with: a vehicle compares losses with Th and nothing else."""

    schema_version: Literal[2] = SCHEMA_VERSION
    kind: Literal["threshold"] = "threshold"
    intersection: IntersectionId
    threshold: NonNeg | None
    model_version: Count
    trained_sim_time: NonNeg = 0.0  # sim seconds of experience the trainer's steps stand for (flow control)
    train_steps: Count = 0


class Clock(_Wire):
    """VI → ET, about once a simulated second: how far the interactor's world has run, and its counters."""

    schema_version: Literal[2] = SCHEMA_VERSION
    kind: Literal["clock"] = "clock"
    intersection: IntersectionId
    run_id: RunId  # new at every interactor start: its clock may restart only with a new run id
    sim_time: NonNeg
    generated: Count
    uploaded: Count


class EdgeMetrics(_Wire):
    """Per-episode figures of one intersection (Section V-B) and its upload counters."""

    schema_version: Literal[2] = SCHEMA_VERSION
    kind: Literal["edge_metrics"] = "edge_metrics"
    intersection: IntersectionId
    episode: Count
    sim_time: NonNeg
    vehicles: Count
    collided: Count
    collision_ratio: Annotated[float, Field(ge=0, le=1)]
    mean_velocity: NonNeg
    discomfort_sum: NonNeg
    discomfort_per_step: NonNeg
    waiting: Count
    generated: Count
    uploaded: Count
    discarded: Count
    bytes_sent: Count
    model_version: Count = 0
    global_version: Count = 0  # the global model the episode drove (or its edge model descends from)


class RoundStart(_Wire):
    schema_version: Literal[2] = SCHEMA_VERSION
    kind: Literal["round_start"] = "round_start"
    run_id: RunId  # the aggregator run the round belongs to
    round: Count
    weights: WireWeights
    deadline_s: Annotated[float, Field(gt=0)]
    strategy: Annotated[str, Field(min_length=1)]
    global_version: Count
    state_features: StateFeatures = DEFAULT_FEATURES  # the state layout the weights read
    signature: bytes | None = Field(None, min_length=64, max_length=64)  # Ed25519 of the signer (common/signing.py)


class LocalUpdate(_Wire):
    schema_version: Literal[2] = SCHEMA_VERSION
    kind: Literal["local_update"] = "local_update"
    run_id: RunId  # the aggregator run the round belongs to
    round: Count
    intersection: IntersectionId
    weights: WireWeights
    density: Annotated[float, Field(gt=0)]
    samples: Count
    train_loss: NonNeg
    steps: Count
    state_features: StateFeatures = DEFAULT_FEATURES  # the state layout the weights read
    signature: bytes | None = Field(None, min_length=64, max_length=64)  # Ed25519 of the signer (common/signing.py)


class GlobalModel(_Wire):
    schema_version: Literal[2] = SCHEMA_VERSION
    kind: Literal["global_model"] = "global_model"
    run_id: RunId  # the aggregator run the round belongs to
    round: Count
    version: Count
    weights: WireWeights
    strategy: Annotated[str, Field(min_length=1)]
    state_features: StateFeatures = DEFAULT_FEATURES  # the state layout the weights read
    signature: bytes | None = Field(None, min_length=64, max_length=64)  # Ed25519 of the signer (common/signing.py)


# A snapshot's vehicles travel as fixed records too: 15 bytes a vehicle instead of a msgpack map each.
SNAPSHOT_VEHICLE = np.dtype([
    ("vehicle_id", "<u4"), ("lane", "u1"), ("driver", "u1"), ("collided", "u1"), ("position", "<f4"), ("velocity", "<f4"),
])
SNAPSHOT_DRIVERS = ("rule", "model", "fallback")  # `driver` codes: who chose the vehicle's action in the last step
SNAPSHOT_MAX_VEHICLES = 512  # four 155 m lanes hold at most about 300 vehicles 2 m long; more is not a real intersection


class Snapshot(_Wire):
    """VI → monitor, a few times a wall-clock second and only while someone subscribes: where every controlled
    vehicle of one intersection is, how fast it goes, who drives it and whether it has collided; the geometry
    travels along so a viewer can draw the intersection to scale without the interactor's config."""

    schema_version: Literal[2] = SCHEMA_VERSION
    kind: Literal["snapshot"] = "snapshot"
    intersection: IntersectionId
    run_id: RunId
    sim_time: NonNeg
    episode: Count
    lane_length: Annotated[float, Field(gt=0)]
    conflict_offset: Annotated[float, Field(gt=0)]
    model_version: Count
    global_version: Count
    collided_total: Count  # vehicles of this episode that collided so far (those that left included)
    vehicles: bytes = Field(strict=True, max_length=SNAPSHOT_MAX_VEHICLES * SNAPSHOT_VEHICLE.itemsize)

    @model_validator(mode="after")
    def _records(self) -> "Snapshot":
        if len(self.vehicles) % SNAPSHOT_VEHICLE.itemsize:
            raise ValueError(f"vehicles hold {len(self.vehicles)} bytes, not a whole number of "
                             f"{SNAPSHOT_VEHICLE.itemsize}-byte records")
        rows = np.frombuffer(self.vehicles, dtype=SNAPSHOT_VEHICLE)
        if not (np.isfinite(rows["position"]).all() and np.isfinite(rows["velocity"]).all()):
            raise ValueError("vehicle positions or velocities contain NaN or inf")
        if (rows["lane"] >= 4).any() or (rows["driver"] >= len(SNAPSHOT_DRIVERS)).any() or (rows["collided"] > 1).any():
            raise ValueError("a vehicle's lane, driver or collided flag is not one of its codes")
        return self

    def rows(self) -> np.ndarray:
        """The vehicles as :data:`SNAPSHOT_VEHICLE` records (read-only)."""
        return np.frombuffer(self.vehicles, dtype=SNAPSHOT_VEHICLE)


Message = ExperienceBatch | EdgeModel | Threshold | Clock | EdgeMetrics | RoundStart | LocalUpdate | GlobalModel | Snapshot
MESSAGE_TYPES: dict[str, type[_Wire]] = {
    cls.model_fields["kind"].default: cls
    for cls in (ExperienceBatch, EdgeModel, Threshold, Clock, EdgeMetrics, RoundStart, LocalUpdate, GlobalModel, Snapshot)
}
