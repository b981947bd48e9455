"""The state a policy reads and the record it travels in (paper Section III-C; docs/ARCHITECTURE.md, "State layout").

A state is d = 24 float32 values, six blocks of four. The first block is the ego vehicle, the others
come from its cyber lane (`vehicle_interactor.cyber_lane`):

    ego        [position (m: signed distance to the centre, lane_length at entry, decreasing),
                velocity (m/s), acceleration (the effective one, m/s²), last action (the commanded one, m/s²)]
    neighbour  [gap = its projected position − ego's position (m; `pad_gap` when absent), velocity,
                acceleration, last action], the nearest by |gap| first

Which vehicles fill the six blocks is the layout, `state.features` of the config:

* ``reservation`` (the default): ego, its 4 nearest neighbours, and as the last block the ego's slot
  reservation [slack = v_max·R − D (m), the mean speed D/R the slot asks for (m/s, at most 2·v_max), R (s,
  at most :data:`RESERVATION_HORIZON_S`), 1 if it holds a slot], D its distance to its first conflict point
  and R the time to its slot: what the default expert decides from (docs/DESIGN-CHOICES.md, "State (d = 24)").
* ``paper``: ego and its 5 nearest neighbours, the paper's state.

Both are d = 24, so the network, the aggregation and the experience record are the same for both; the
record's version byte names the layout, so a trainer refuses states of the other one. This module is the
one place that knows the sizes, the names, the input scaling of the network, the range of every value and
the record's columns; the world, the codec, validation, the policies and the ONNX export read them here.
"""

from __future__ import annotations

from typing import TYPE_CHECKING, Literal, NamedTuple, get_args

import numpy as np

if TYPE_CHECKING:
    from common.config import WorldParams

# ------------------------------------------------------------------------------------------ sizes
FEATURES_PER_VEHICLE = 4  # position (or gap), velocity, acceleration, last action
VEHICLE_BLOCKS = 6  # ego + five others: d = 24 is fixed by the wire record and the network's first layer
STATE_DIM = FEATURES_PER_VEHICLE * VEHICLE_BLOCKS
NEIGHBOURS = VEHICLE_BLOCKS - 1  # what the world finds per ego; the reservation layout overwrites the last

StateFeatures = Literal["paper", "reservation"]  # `state.features`: which layout a model reads
LAYOUTS: tuple[str, ...] = get_args(StateFeatures)
DEFAULT_FEATURES: StateFeatures = "reservation"
NEIGHBOURS_IN_LAYOUT = {"paper": NEIGHBOURS, "reservation": NEIGHBOURS - 1}
DEFAULT_PAD_GAP = 200.0  # m: the gap of an absent neighbour, beyond any real one (|gap| ≤ lane_length + 3·offset)
RESERVATION_HORIZON_S = 15.0  # a slot further ahead than this reads as this far

EGO_FEATURES = ("position", "velocity", "acceleration", "last_action")
NEIGHBOUR_FEATURES = ("gap", "velocity", "acceleration", "last_action")
RESERVATION_FEATURES = ("slack", "slot_speed", "time_to_slot", "holds_slot")


def feature_names(features: str) -> tuple[str, ...]:
    """The name of each of the 24 values of a state of layout `features`, e.g. ``neighbour2.gap``."""
    n = NEIGHBOURS_IN_LAYOUT[features]
    names = [f"ego.{f}" for f in EGO_FEATURES]
    for i in range(1, n + 1):
        names += [f"neighbour{i}.{f}" for f in NEIGHBOUR_FEATURES]
    if features == "reservation":
        names += [f"reservation.{f}" for f in RESERVATION_FEATURES]
    return tuple(names)


# -------------------------------------------------------------------------------- input scaling
# Fixed numbers, not read from a config, so that a set of weights means the same in every run: the
# default world's lane_length, v_max and a_max (the paper's Table "Experimental Parameters").
ACTION_SCALE = 3.0  # m/s²: the policy's output is 3·tanh, the acceleration range [−3, 3] by construction
VEHICLE_SCALE = (150.0, 13.0, 3.0, 3.0)  # position or gap (m), velocity (m/s), acceleration, last action (m/s²)
FEATURE_SCALE = np.tile(np.asarray(VEHICLE_SCALE, dtype=np.float32), VEHICLE_BLOCKS)  # both layouts alike
FEATURE_SCALE.setflags(write=False)


# --------------------------------------------------------------------------------------- ranges
def observed_bounds(world: "WorldParams", pad_gap: float, features: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), float64 (24,): the range of every value this world can put into a state.

    Ego: position in [exit, entry] (a vehicle past the exit is no longer observed), velocity in [v_min,
    v_max] (Eq. 1 clips it there), effective acceleration and last action in [a_min, a_max]. A neighbour's
    projected position lies in [−3·offset, lane_length + 2·offset] (±2·offset for a crossing lane), so
    |gap| ≤ lane_length + 3·offset, or the pad; its velocity is 0 when absent. The reservation block:
    slack > −(lane_length − offset) (D is at most that), mean speed in [0, 2·v_max], R in [0, horizon], a flag."""
    reach = world.lane_length + 3 * world.conflict_offset
    ego = ([world.exit_position, world.v_min, world.a_min, world.a_min], [world.lane_length, world.v_max, world.a_max, world.a_max])
    neighbour = ([min(-reach, pad_gap), 0.0, world.a_min, world.a_min], [max(reach, pad_gap), world.v_max, world.a_max, world.a_max])
    blocks = [ego] + [neighbour] * NEIGHBOURS
    if features == "reservation":
        h = RESERVATION_HORIZON_S
        blocks[-1] = ([-(world.lane_length - world.conflict_offset), 0.0, 0.0, 0.0], [world.v_max * h, 2 * world.v_max, h, 1.0])
    low = np.concatenate([np.asarray(b[0], dtype=np.float64) for b in blocks])
    high = np.concatenate([np.asarray(b[1], dtype=np.float64) for b in blocks])
    return low, high


def plausible_bounds(world: "WorldParams", pad_gap: float, features: str) -> tuple[np.ndarray, np.ndarray]:
    """(low, high), float64 (24,): what a receiver accepts in a peer's state (:mod:`common.validation`).

    A peer is held to the world's physics, not to its control choices: :func:`observed_bounds` with every
    velocity allowed down to 0 (v_min is where this world clips, not what a vehicle can do) and every
    position up to one step at v_max past the exit, so every gap one such step wider on both sides."""
    low, high = observed_bounds(world, pad_gap, features)
    step, vehicles = world.v_max * world.dt, 1 + NEIGHBOURS_IN_LAYOUT[features]
    low[1:FEATURES_PER_VEHICLE * vehicles:FEATURES_PER_VEHICLE] = 0.0  # the velocities
    low[0] -= step  # the ego's position
    gaps = slice(FEATURES_PER_VEHICLE, FEATURES_PER_VEHICLE * vehicles, FEATURES_PER_VEHICLE)
    reach = world.lane_length + 3 * world.conflict_offset + step
    low[gaps], high[gaps] = np.minimum(low[gaps], -reach), np.maximum(high[gaps], reach)
    return low, high


# ------------------------------------------------------------------------------ the wire record
# Experience travels in a fixed binary record, not msgpack: it is the one message sent per vehicle per step.
EXPERIENCE_MARKER = 0xC1  # a byte msgpack never uses: an older (msgpack) receiver refuses it as invalid msgpack
EXPERIENCE_WIRE_VERSIONS = {"paper": 1, "reservation": 2}  # the version byte names the layout: a mixed fleet is refused
RULE_ACTION_COLUMN = STATE_DIM  # `values` holds the state, then the rule's action, then the selection loss
LOSS_COLUMN = STATE_DIM + 1  # (π(s) − a)², NaN where there was none (no model yet)
EXPERIENCE_VALUES = STATE_DIM + 2
EXPERIENCE_RECORD = np.dtype([
    ("marker", "u1"), ("version", "u1"), ("model_version", "<u4"), ("sim_time", "<f8"),
    ("values", "<f4", (EXPERIENCE_VALUES,)),
])  # 118 bytes for 104 bytes of float32 content; intersection and vehicle id are in the key
STATE_DTYPE = np.dtype("<f4")  # a state stored as bytes (the edge trainer's SQLite store) is STATE_BYTES of these
STATE_BYTES = STATE_DIM * STATE_DTYPE.itemsize


class ExperienceColumns(NamedTuple):
    """The columns of n experience records, as the experience store takes them."""

    states: np.ndarray  # (n, 24) float32
    rule_actions: np.ndarray  # (n,)
    sim_times: np.ndarray  # (n,) s
    losses: np.ndarray  # (n,), NaN: none


def experience_records(states: np.ndarray, rule_actions: np.ndarray, losses: np.ndarray | None, sim_time: float,
                       model_version: int, features: str = "paper") -> np.ndarray:
    """n experience records (one vehicle step each) of :data:`EXPERIENCE_RECORD`; ``losses`` None: no model yet;
    the version byte says which layout (`features`) the states have (``paper``, the wire's first version, when
    not given: a vehicle passes its `state.features`)."""
    states = np.asarray(states, dtype=np.float32).reshape(-1, STATE_DIM)
    records = np.zeros(states.shape[0], dtype=EXPERIENCE_RECORD)
    records["marker"], records["version"] = EXPERIENCE_MARKER, EXPERIENCE_WIRE_VERSIONS[features]
    records["model_version"], records["sim_time"] = model_version, sim_time
    records["values"][:, :STATE_DIM] = states
    records["values"][:, RULE_ACTION_COLUMN] = rule_actions
    records["values"][:, LOSS_COLUMN] = np.nan if losses is None else losses
    return records


def record_columns(records: np.ndarray) -> ExperienceColumns:
    """The state, rule action, simulated time and loss of each :data:`EXPERIENCE_RECORD` record (views, no copy)."""
    values = records["values"]
    return ExperienceColumns(values[:, :STATE_DIM], values[:, RULE_ACTION_COLUMN], records["sim_time"], values[:, LOSS_COLUMN])
