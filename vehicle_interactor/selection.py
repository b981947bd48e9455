"""Which experiences a vehicle uploads: loss-aware selection (paper Section IV, Eq. 13) and adaptive selection.

Adaptive selection (docs/DESIGN-CHOICES.md, "Adaptive selection") skips a vehicle's step when its state and
the rule's action are near-duplicates of the last experience that vehicle uploaded: at 10 Hz consecutive
states differ by centimetres, and the trainer learns nothing from the copy. A step whose loss under the
current model is high is uploaded whatever its novelty. Pure functions plus one small per-episode memory.
"""

from __future__ import annotations

import numpy as np

from common.state_layout import ACTION_SCALE, FEATURE_SCALE


def select_for_upload(losses: np.ndarray | None, threshold: float | None) -> np.ndarray | None:
    """Loss-aware selection (Section IV): upload where loss > Th; None means upload everything."""
    if losses is None or threshold is None:
        return None
    return losses > threshold


def novelty(states: np.ndarray, actions: np.ndarray, last_states: np.ndarray, last_actions: np.ndarray) -> np.ndarray:
    """Per row, the largest change of any state value or of the rule's action, each in units of its scale
    (the network's own input scaling: position/gap 150 m, velocity 13 m/s, accelerations 3 m/s²)."""
    ds = np.abs(np.asarray(states, dtype=np.float32) - last_states) / FEATURE_SCALE
    da = np.abs(np.asarray(actions, dtype=np.float32) - last_actions) / np.float32(ACTION_SCALE)
    return np.maximum(ds.mean(axis=1), da)


def adaptive_keep(change: np.ndarray, seen: np.ndarray, losses: np.ndarray | None, min_change: float,
                  high_loss: float) -> np.ndarray:
    """Upload a vehicle's first step, a step that changed by more than `min_change` since its last upload,
    and any step the model gets badly wrong (loss > `high_loss`)."""
    keep = ~seen | (change > min_change)
    if losses is not None:
        keep |= np.asarray(losses) > high_loss
    return keep


class LastUploads:
    """The state and rule action each vehicle last uploaded, for one episode (vehicle ids are per episode,
    so the memory is cleared with each episode and holds at most the vehicles of one)."""

    def __init__(self, state_dim: int) -> None:
        self.state_dim = state_dim
        self.clear()

    def clear(self) -> None:
        self.rows: dict[int, int] = {}
        self.states = np.zeros((64, self.state_dim), dtype=np.float32)
        self.actions = np.zeros(64, dtype=np.float32)

    def _rows(self, vehicle_ids: np.ndarray, add: bool) -> np.ndarray:
        out = np.empty(len(vehicle_ids), dtype=np.int64)
        for i, v in enumerate(vehicle_ids):
            row = self.rows.get(int(v), -1)
            if row < 0 and add:
                row = self.rows[int(v)] = len(self.rows)
            out[i] = row
        if add and len(self.rows) > len(self.actions):  # grow by doubling
            grow = max(len(self.rows), 2 * len(self.actions)) - len(self.actions)
            self.states = np.concatenate([self.states, np.zeros((grow, self.state_dim), np.float32)])
            self.actions = np.concatenate([self.actions, np.zeros(grow, np.float32)])
        return out

    def lookup(self, vehicle_ids: np.ndarray) -> tuple[np.ndarray, np.ndarray, np.ndarray]:
        """(seen, last states, last actions) of these vehicles (row 0's values where unseen)."""
        rows = self._rows(vehicle_ids, add=False)
        seen = rows >= 0
        safe = np.where(seen, rows, 0)
        return seen, self.states[safe], self.actions[safe]

    def remember(self, vehicle_ids: np.ndarray, states: np.ndarray, actions: np.ndarray) -> None:
        rows = self._rows(vehicle_ids, add=True)
        self.states[rows], self.actions[rows] = states, actions
