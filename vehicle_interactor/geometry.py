"""The four-approach, straight-only intersection (docs/ARCHITECTURE.md, "World"), as constant tables.

Lanes (right-hand traffic, one lane per approach): 0 = N→S, 1 = S→N, 2 = E→W, 3 = W→E.
A vehicle's `position` is its signed distance to the centre along its path: 150 at entry,
decreasing, 0 at the centre. Each path crosses the two perpendicular paths once 5 m before the
centre (its *first* conflict point) and once 5 m after it (its *second*). Opposite lanes never meet.
"""

from __future__ import annotations

import numpy as np

N_LANES = 4
LANE_NAMES = ("N->S", "S->N", "E->W", "W->E")

# FIRST_CROSS[i]: the lane that lane i meets at its first conflict point (+offset on lane i,
# where that lane is at -offset); SECOND_CROSS[i]: the one it meets at -offset (that lane at +offset).
FIRST_CROSS = np.array([2, 3, 1, 0])
SECOND_CROSS = np.array([3, 2, 0, 1])

# Conflict point ids: CP_FIRST[i] is lane i's first conflict point, CP_SECOND[i] its second.
# 0 = {N->S, E->W} at (-o, +o); 1 = {N->S, W->E} at (-o, -o); 2 = {S->N, W->E} at (+o, -o);
# 3 = {S->N, E->W} at (+o, +o).
CP_FIRST = np.array([0, 2, 3, 1])
CP_SECOND = np.array([1, 3, 0, 2])

# x = X_FROM_POS[i]·position + X_CONST[i]·offset, likewise y.
_X_FROM_POS = np.array([0.0, 0.0, 1.0, -1.0])
_X_CONST = np.array([-1.0, 1.0, 0.0, 0.0])
_Y_FROM_POS = np.array([1.0, -1.0, 0.0, 0.0])
_Y_CONST = np.array([0.0, 0.0, 1.0, -1.0])


def lane_xy(lane: np.ndarray, position: np.ndarray, offset: float) -> tuple[np.ndarray, np.ndarray]:
    """Plane coordinates (m, centre at 0,0, north = +y, east = +x) of vehicles on `lane` at `position`."""
    x = _X_FROM_POS[lane] * position + _X_CONST[lane] * offset
    y = _Y_FROM_POS[lane] * position + _Y_CONST[lane] * offset
    return x, y


# Source lanes of lane i's cyber-lane: itself, then its first- and second-cross lanes.
CYBER_LANE_SOURCES = np.stack([np.arange(N_LANES), FIRST_CROSS, SECOND_CROSS], axis=1)
# Where each source meets ego, in units of the conflict offset: on ego's lane (EGO_CP_SIGN) and on the
# source's own lane (SOURCE_CP_SIGN). The first-cross lane meets ego at ego's +o and its own -o.
EGO_CP_SIGN = np.array([0.0, 1.0, -1.0])
SOURCE_CP_SIGN = np.array([0.0, -1.0, 1.0])
# Projection onto ego's lane keeps the signed distance to the shared conflict point (Section III-C):
# projected = position + (EGO_CP_SIGN - SOURCE_CP_SIGN)·offset, i.e. +2o, -2o, and 0 for ego's lane.
PROJECTION_SIGN = EGO_CP_SIGN - SOURCE_CP_SIGN
