"""Cyber-lane projection and the d = 24 neighbour state (paper Section III-C, docs/ARCHITECTURE.md, "World").

For an ego vehicle on lane i, every vehicle on i and on the two lanes crossing i is placed on i's
*cyber lane*: a crossing vehicle keeps its signed distance to the conflict point it shares with ego.
The state's blocks and sizes are :mod:`common.state_layout`'s; this module fills them.
All functions are vectorized over (intersection, lane, slot) and do no I/O.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from common.state_layout import DEFAULT_PAD_GAP, FEATURES_PER_VEHICLE, NEIGHBOURS, RESERVATION_HORIZON_S
from vehicle_interactor.fleet import Fleet
from vehicle_interactor.geometry import CYBER_LANE_SOURCES, EGO_CP_SIGN, PROJECTION_SIGN, SOURCE_CP_SIGN


@dataclass
class CyberLane:
    """Every active ego's view of its cyber lane, over (ego, candidate).

    Egos are the active slots in `np.nonzero(fleet.active)` order (`egos` holds those index arrays);
    candidates are the slots of ego's lane, then of its first-cross lane, then its second-cross lane.
    `gap` and `valid` are (N, 3K); the candidates' own fields stay (B·4, 3K), one row per
    (intersection, ego lane), and `pick` reads them for chosen candidates only.
    """

    egos: tuple[np.ndarray, np.ndarray, np.ndarray]  # (intersection, lane, slot) of each ego
    rows: np.ndarray  # (N,) each ego's row in the (B·4, 3K) source fields
    gap: np.ndarray  # projected candidate position − ego position (m); < 0 means ahead of ego
    valid: np.ndarray  # candidate exists, is not ego, and passed the optional arrival-time filter
    velocity: np.ndarray  # (B·4, 3K) candidates' own fields
    acceleration: np.ndarray
    last_action: np.ndarray

    def pick(self, field: np.ndarray, idx: np.ndarray) -> np.ndarray:
        """A source field at candidate indices idx of shape (N, …)."""
        return field[self.rows.reshape((-1,) + (1,) * (idx.ndim - 1)), idx]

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
    projected = _gather_sources(fleet.position) + np.repeat(PROJECTION_SIGN * offset, k)
    ego_pos = fleet.position[b, lane, slot][:, None]
    gap = projected[rows] - ego_pos
    valid = _gather_sources(fleet.active)[rows]
    valid[np.arange(slot.size), slot] = False  # ego itself
    velocity = _gather_sources(fleet.velocity)
    if arrival_time_filter is not None:
        raw = projected[rows] - np.repeat(PROJECTION_SIGN * offset, k)
        with np.errstate(divide="ignore", invalid="ignore"):
            t_ego = (ego_pos - np.repeat(EGO_CP_SIGN, k) * offset) / fleet.velocity[b, lane, slot][:, None]
            t_cand = (raw - np.repeat(SOURCE_CP_SIGN, k) * offset) / velocity[rows]
        crossing = np.repeat(np.array([False, True, True]), k)
        valid &= ~crossing | (np.abs(t_ego - t_cand) <= arrival_time_filter)
    return CyberLane(
        egos=(b, lane, slot),
        rows=rows,
        gap=gap,
        valid=valid,
        velocity=velocity,
        acceleration=_gather_sources(fleet.acceleration),
        last_action=_gather_sources(fleet.last_action),
    )


def smallest_per_row(values: np.ndarray, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Column indices (rows, n) of the n smallest non-negative values of each row, smallest first, and
    whether each is finite.

    One plain sort of int64 keys: a non-negative float's bit pattern orders like the float, and the
    column index rides in its lowest bits (a change of a few ulps). On short rows this is several
    times faster than argpartition + argsort.
    """
    m = values.shape[1]
    bits = max(1, (m - 1).bit_length())
    keys = np.ascontiguousarray(values, dtype=np.float64).view(np.int64)
    keys = ((keys >> bits) << bits) | np.arange(m, dtype=np.int64)
    top = np.sort(keys, axis=1)[:, :n]
    idx = top & ((1 << bits) - 1)
    inf_key = (np.array(np.inf).view(np.int64) >> bits) << bits
    return idx, ((top >> bits) << bits) < inf_key


def cyber_lane_neighbors(view: CyberLane, n: int) -> tuple[np.ndarray, np.ndarray]:
    """Indices (N, n) of the n candidates nearest to each ego by |gap|, nearest first, and which exist."""
    distance = np.where(view.valid, np.abs(view.gap), np.inf)
    idx, found = smallest_per_row(distance, min(n, distance.shape[1]))
    if idx.shape[1] < n:  # fewer candidates than neighbours: pad with "absent"
        pad = n - idx.shape[1]
        idx = np.concatenate([idx, np.zeros((idx.shape[0], pad), dtype=idx.dtype)], axis=1)
        found = np.concatenate([found, np.zeros((found.shape[0], pad), dtype=bool)], axis=1)
    return idx, found


def cyber_lane_state(
    fleet: Fleet,
    offset: float,
    n_neighbors: int = NEIGHBOURS,
    pad_gap: float = DEFAULT_PAD_GAP,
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
    state[:, 1:, 0] = np.take_along_axis(view.gap, idx, axis=1)
    for j, field in enumerate((view.velocity, view.acceleration, view.last_action), start=1):
        state[:, 1:, j] = view.pick(field, idx)
    state[:, 1:][~found] = (pad_gap, 0.0, 0.0, 0.0)
    return state.reshape(n, FEATURES_PER_VEHICLE * (1 + n_neighbors))




def reservation_features(plan_time: np.ndarray, position: np.ndarray, now: float, offset: float, v_max: float) -> np.ndarray:
    """The ego's slot reservation as the reservation layout's last block, (N, 4) float32: [slack = v_max·R − D (m), the mean
    speed D/R the slot asks for (m/s), R (s), 1 if it holds a slot ahead], with D its distance to its first
    conflict point and R = plan_time − now; zeros once the slot is passed or with none (the paper rule).

    The `default` expert tracks exactly this slot; the paper's state cannot see it, so a network imitating
    the expert from the paper's state must guess who goes first at a conflict (README, "The learned policy": `python -m experiments.policy_probe`)."""
    distance = position - offset
    remaining = plan_time - now
    holds = np.isfinite(remaining) & (distance > 0) & (remaining > 0)
    r = np.where(holds, np.minimum(remaining, RESERVATION_HORIZON_S), 1.0)
    d = np.where(holds, distance, 0.0)
    out = np.zeros((plan_time.shape[0], FEATURES_PER_VEHICLE), dtype=np.float32)
    out[:, 0] = np.where(holds, v_max * r - d, 0.0)
    out[:, 1] = np.where(holds, np.minimum(d / r, 2 * v_max), 0.0)
    out[:, 2] = np.where(holds, r, 0.0)
    out[:, 3] = holds
    return out


@dataclass
class FrontBack:
    """Nearest cyber-lane vehicle ahead (gap ≤ 0) and behind (gap > 0) of each ego; inf when none."""

    d_front: np.ndarray
    d_back: np.ndarray
    v_front: np.ndarray
    v_back: np.ndarray
    a_front: np.ndarray


def _nearest(view: CyberLane, distance: np.ndarray, offset: int) -> tuple[np.ndarray, np.ndarray]:
    """Row-wise minimum of `distance` (inf = not a candidate) and the candidate index it sits at."""
    i = np.argmin(distance, axis=1)
    return distance[np.arange(i.size), i], i + offset


def nearest_ahead(view: CyberLane, candidates: slice = slice(None)) -> tuple[np.ndarray, np.ndarray]:
    """Distance to, and velocity of, the nearest cyber-lane vehicle ahead (gap ≤ 0); inf / NaN if none."""
    gap, valid = view.gap[:, candidates], view.valid[:, candidates]
    d, i = _nearest(view, np.where(valid & (gap <= 0), -gap, np.inf), candidates.start or 0)
    return d, np.where(np.isfinite(d), view.pick(view.velocity, i), np.nan)


def nearest_front_back(view: CyberLane, candidates: slice = slice(None)) -> FrontBack:
    """Front and back neighbours; `candidates` restricts the search (e.g. to ego's own lane)."""
    gap, valid = view.gap[:, candidates], view.valid[:, candidates]
    offset = candidates.start or 0
    d_front, fi = _nearest(view, np.where(valid & (gap <= 0), -gap, np.inf), offset)
    d_back, bi = _nearest(view, np.where(valid & (gap > 0), gap, np.inf), offset)
    has_front, has_back = np.isfinite(d_front), np.isfinite(d_back)
    return FrontBack(
        d_front=d_front,
        d_back=d_back,
        v_front=np.where(has_front, view.pick(view.velocity, fi), np.nan),
        v_back=np.where(has_back, view.pick(view.velocity, bi), np.nan),
        a_front=np.where(has_front, view.pick(view.acceleration, fi), 0.0),
    )
