"""Cyber-lane projection and the d = 24 neighbour state (paper Section III-C, DESIGN.md §3).

For an ego vehicle on lane i, every vehicle on i and on the two lanes crossing i is placed on i's
*cyber lane*: a crossing vehicle keeps its signed distance to the conflict point it shares with ego.
All functions are vectorized over (intersection, lane, slot) and do no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.fleet import Fleet
from common.geometry import CYBER_LANE_SOURCES, EGO_CP_SIGN, PROJECTION_SIGN, SOURCE_CP_SIGN

FEATURES_PER_VEHICLE = 4  # position (or gap), velocity, acceleration, last action


def state_dim(n_neighbors: int) -> int:
    return FEATURES_PER_VEHICLE * (1 + n_neighbors)


@dataclass
class CyberLane:
    """Every active ego's view of its cyber lane: arrays of shape (N, 3K) over (ego, candidate).

    Egos are the active slots in `np.nonzero(fleet.active)` order (`egos` holds those index arrays);
    candidates are the slots of ego's lane, then of its first-cross lane, then its second-cross lane.
    """

    egos: tuple[np.ndarray, np.ndarray, np.ndarray]  # (intersection, lane, slot) of each ego
    gap: np.ndarray  # projected candidate position − ego position (m); < 0 means ahead of ego
    valid: np.ndarray  # candidate exists, is not ego, and passed the optional arrival-time filter
    velocity: np.ndarray  # candidates' own fields
    acceleration: np.ndarray
    last_action: np.ndarray

    def ego_index(self, b: int, lane: int, slot: int) -> int:
        """Row of the ego in slot (b, lane, slot)."""
        hit = (self.egos[0] == b) & (self.egos[1] == lane) & (self.egos[2] == slot)
        return int(np.nonzero(hit)[0][0])


def _gather_sources(field: np.ndarray) -> np.ndarray:
    """(B, 4, K) → (B·4, 3K): for each (intersection, ego lane), the field over its source lanes."""
    b, _, k = field.shape
    return field[:, CYBER_LANE_SOURCES, :].reshape(b * 4, 3 * k)


def cyber_lane(fleet: Fleet, offset: float, arrival_time_filter: float | None = None) -> CyberLane:
    """Project every vehicle onto every active ego's cyber lane."""
    k = fleet.capacity
    b, lane, slot = np.nonzero(fleet.active)
    rows = b * 4 + lane
    raw = _gather_sources(fleet.position)[rows]
    ego_pos = fleet.position[b, lane, slot][:, None]
    gap = raw + np.repeat(PROJECTION_SIGN * offset, k) - ego_pos
    valid = _gather_sources(fleet.active)[rows]
    valid[np.arange(slot.size), slot] = False  # ego itself
    velocity = _gather_sources(fleet.velocity)[rows]
    if arrival_time_filter is not None:
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ego = (ego_pos - np.repeat(EGO_CP_SIGN, k) * offset) / fleet.velocity[b, lane, slot][:, None]
            t_cand = (raw - np.repeat(SOURCE_CP_SIGN, k) * offset) / velocity
        crossing = np.repeat(np.array([False, True, True]), k)
        valid &= ~crossing | (np.abs(t_ego - t_cand) <= arrival_time_filter)
    return CyberLane(
        egos=(b, lane, slot),
        gap=gap,
        valid=valid,
        velocity=velocity,
        acceleration=_gather_sources(fleet.acceleration)[rows],
        last_action=_gather_sources(fleet.last_action)[rows],
    )


def cyber_lane_neighbors(view: CyberLane, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (N, n) of the n candidates nearest to each ego by |gap|, nearest first, and which exist."""
    distance = np.where(view.valid, np.abs(view.gap), np.inf)
    m = distance.shape[-1]
    rows = np.arange(distance.shape[0])[:, None]
    part = np.argpartition(distance, n - 1, axis=-1)[:, :n] if m > n else np.broadcast_to(np.arange(m), (distance.shape[0], m))
    order = np.argsort(distance[rows, part], axis=-1, kind="stable")
    idx = part[rows, order]
    found = np.isfinite(distance[rows, idx])
    if m < n:  # fewer candidates than neighbours: pad with "absent"
        pad = n - m
        idx = np.concatenate([idx, np.zeros(idx.shape[:-1] + (pad,), dtype=idx.dtype)], axis=-1)
        found = np.concatenate([found, np.zeros(found.shape[:-1] + (pad,), dtype=bool)], axis=-1)
    return idx, found


def cyber_lane_state(
    fleet: Fleet,
    offset: float,
    n_neighbors: int = 5,
    pad_gap: float = 200.0,
    arrival_time_filter: float | None = None,
    view: CyberLane | None = None,
) -> np.ndarray:
    """The state of every active vehicle, (N, 4·(1+n)) float32 in `np.nonzero(fleet.active)` order: ego
    [position, v, a, last action], then per neighbour (nearest first) [gap, v, a, last action]; absent
    neighbours are [pad_gap, 0, 0, 0]."""
    view = view if view is not None else cyber_lane(fleet, offset, arrival_time_filter)
    idx, found = cyber_lane_neighbors(view, n_neighbors)
    n = idx.shape[0]
    b, lane, slot = view.egos
    state = np.empty((n, 1 + n_neighbors, FEATURES_PER_VEHICLE), dtype=np.float32)
    state[:, 0, 0] = fleet.position[b, lane, slot]
    state[:, 0, 1] = fleet.velocity[b, lane, slot]
    state[:, 0, 2] = fleet.acceleration[b, lane, slot]
    state[:, 0, 3] = fleet.last_action[b, lane, slot]
    rows = np.arange(n)[:, None]
    for j, field in enumerate((view.gap, view.velocity, view.acceleration, view.last_action)):
        state[:, 1:, j] = field[rows, idx]
    state[:, 1:][~found] = (pad_gap, 0.0, 0.0, 0.0)
    return state.reshape(n, FEATURES_PER_VEHICLE * (1 + n_neighbors))


@dataclass
class FrontBack:
    """Nearest cyber-lane vehicle ahead (gap ≤ 0) and behind (gap > 0) of each ego; inf when none."""

    d_front: np.ndarray
    d_back: np.ndarray
    v_front: np.ndarray
    v_back: np.ndarray
    a_front: np.ndarray


def nearest_front_back(view: CyberLane, candidates: slice = slice(None)) -> FrontBack:
    """Front and back neighbours; `candidates` restricts the search (e.g. to ego's own lane)."""
    gap = view.gap[..., candidates]
    valid = view.valid[..., candidates]
    front_d = np.where(valid & (gap <= 0), -gap, np.inf)
    back_d = np.where(valid & (gap > 0), gap, np.inf)
    fi = np.argmin(front_d, axis=-1)[..., None]
    bi = np.argmin(back_d, axis=-1)[..., None]
    def at(field: np.ndarray, i: np.ndarray) -> np.ndarray:
        return np.take_along_axis(field[..., candidates], i, axis=-1)[..., 0]

    d_front = np.take_along_axis(front_d, fi, axis=-1)[..., 0]
    d_back = np.take_along_axis(back_d, bi, axis=-1)[..., 0]
    has_front, has_back = np.isfinite(d_front), np.isfinite(d_back)
    return FrontBack(
        d_front=d_front,
        d_back=d_back,
        v_front=np.where(has_front, at(view.velocity, fi), np.nan),
        v_back=np.where(has_back, at(view.velocity, bi), np.nan),
        a_front=np.where(has_front, at(view.acceleration, fi), 0.0),
    )
