"""Semantic checks at the trust boundary: what a message that decodes may still not claim.

The codec (:mod:`common.codec`) proves a payload is a well-formed DUCF message with finite floats; this
module proves its values are *plausible* for the configured world: actions within the physical
limits, states within the geometry (:func:`common.state_layout.plausible_bounds`), times, counts,
densities and weights within the bounds of ``[limits]``. Every check returns a short, fixed reason
code (``None``: fine), so refusals can be counted per kind and reason without the counter growing
with what a peer sends. A message that fails is refused, never clipped into use
(docs/DESIGN-CHOICES.md, "Trust boundary").

Stateful rules (a clock that must not run backwards, rounds of one aggregator run) live where that
state is held, a tier's protocol core or the trainer's daemon for its clock; they use the same reason
codes and counter.
"""

from __future__ import annotations

from collections.abc import Mapping
from dataclasses import dataclass

import numpy as np

from common.config import DUCFConfig
from common.messages import Clock, EdgeMetrics, EdgeModel, GlobalModel, LocalUpdate, RoundStart, Snapshot, Threshold
from common.state_layout import ACTION_SCALE, STATE_DIM, plausible_bounds, record_columns

MAX_COUNT = 2**40  # versions, steps and counters: far beyond any real run, far below float/int trouble
_TOL = 1e-3  # float32 rounding at the limits
ROW_REASONS = ("state_out_of_range", "rule_action_out_of_range", "sim_time_out_of_range", "loss_out_of_range")


@dataclass(frozen=True)
class Bounds:
    """Every limit a received value is held to, derived once from a config."""

    state_features: str  # the state layout models must read (`state.features`)
    state_low: np.ndarray  # (24,): common.state_layout.plausible_bounds, widened by float32 rounding
    state_high: np.ndarray
    action_low: float
    action_high: float
    max_loss: float  # (π(s) − a)² with π ∈ [−ACTION_SCALE, ACTION_SCALE] (3·tanh) and a within the action limits
    max_sim_time: float
    max_density: float
    max_samples: int
    max_local_steps: int
    max_weight_abs: float
    max_deadline_s: float
    v_max: float
    lane_length: float
    conflict_offset: float

    @classmethod
    def from_config(cls, cfg: DUCFConfig) -> "Bounds":
        w, lim = cfg.world, cfg.limits
        low, high = plausible_bounds(w, cfg.state.pad_gap, cfg.state.features)
        reach_a = max(abs(w.a_min), abs(w.a_max))
        return cls(cfg.state.features, low - _TOL, high + _TOL, w.a_min - _TOL, w.a_max + _TOL,
                   (ACTION_SCALE + reach_a) ** 2 + _TOL, lim.max_sim_time_s, lim.max_density, cfg.store.max_records,
                   cfg.federation.local_steps, lim.max_weight_abs, lim.max_deadline_s, w.v_max, w.lane_length, w.conflict_offset)


def experience_row_problems(b: Bounds, states: np.ndarray, actions: np.ndarray, sim_times: np.ndarray,
                            losses: np.ndarray) -> np.ndarray:
    """Per row, the index into :data:`ROW_REASONS` of its first problem, or −1 (vectorized over rows).

    ``losses`` holds NaN where there was none (no model yet); any other non-finite value is a problem.
    """
    states = np.asarray(states, dtype=np.float64).reshape(-1, STATE_DIM)
    actions, sim_times, losses = (np.asarray(a, dtype=np.float64).reshape(-1) for a in (actions, sim_times, losses))
    bad = np.stack([
        ~((states >= b.state_low) & (states <= b.state_high)).all(axis=1),  # NaN compares False: refused too
        ~((actions >= b.action_low) & (actions <= b.action_high)),
        ~((sim_times >= 0) & (sim_times <= b.max_sim_time)),
        ~(np.isnan(losses) | ((losses >= 0) & (losses <= b.max_loss))),
    ])
    first = np.argmax(bad, axis=0)
    return np.where(bad.any(axis=0), first, -1)


def weights_problem(b: Bounds, arrays: Mapping[str, np.ndarray]) -> str | None:
    if any(np.abs(a).max(initial=0.0) > b.max_weight_abs for a in arrays.values()):
        return "weights_out_of_range"
    return None


def _counts_problem(*counts: int) -> str | None:
    return "count_out_of_range" if any(c > MAX_COUNT for c in counts) else None


def experience_record_problems(b: Bounds, records: np.ndarray) -> np.ndarray:
    """:func:`experience_row_problems` of :data:`~common.state_layout.EXPERIENCE_RECORD` records (vectorized)."""
    return experience_row_problems(b, *record_columns(records))


def threshold_problem(b: Bounds, msg: Threshold) -> str | None:
    if msg.threshold is not None and msg.threshold > b.max_loss:
        return "threshold_out_of_range"
    if msg.trained_sim_time > b.max_sim_time:
        return "sim_time_out_of_range"
    return _counts_problem(msg.model_version, msg.train_steps)


def clock_problem(b: Bounds, msg: Clock) -> str | None:
    if msg.sim_time > b.max_sim_time:
        return "sim_time_out_of_range"
    if msg.uploaded > msg.generated:
        return "uploaded_exceeds_generated"
    return _counts_problem(msg.generated)


def _features_problem(b: Bounds, msg) -> str | None:
    """A model for another state layout would drive on numbers it was never trained on."""
    return "other_state_features" if msg.state_features != b.state_features else None


def edge_model_problem(b: Bounds, msg: EdgeModel, arrays: Mapping[str, np.ndarray]) -> str | None:
    return _features_problem(b, msg) or _counts_problem(msg.version, msg.global_version) or weights_problem(b, arrays)


def round_start_problem(b: Bounds, msg: RoundStart, arrays: Mapping[str, np.ndarray], strategies: set[str]) -> str | None:
    if msg.strategy not in strategies:
        return "unknown_strategy"
    if _features_problem(b, msg):
        return "other_state_features"
    if msg.deadline_s > b.max_deadline_s:
        return "deadline_out_of_range"
    if msg.global_version > msg.round:
        return "version_ahead_of_round"  # round r starts from at most r aggregations
    return _counts_problem(msg.round, msg.global_version) or weights_problem(b, arrays)


def local_update_problem(b: Bounds, msg: LocalUpdate, arrays: Mapping[str, np.ndarray]) -> str | None:
    if _features_problem(b, msg):
        return "other_state_features"
    if msg.density > b.max_density:
        return "density_out_of_range"
    if msg.samples > b.max_samples:
        return "samples_out_of_range"
    if msg.steps > b.max_local_steps:
        return "steps_out_of_range"
    if msg.train_loss > b.max_loss:
        return "loss_out_of_range"
    return _counts_problem(msg.round) or weights_problem(b, arrays)


def global_model_problem(b: Bounds, msg: GlobalModel, arrays: Mapping[str, np.ndarray]) -> str | None:
    """A run's model version counts the rounds it aggregated, so round r's is at most r + 1: with the
    receivers' round-step bound this keeps a forged version (2⁴⁰) from being adopted, persisted and then
    making every later model look out of step."""
    if msg.version > msg.round + 1:
        return "version_ahead_of_round"
    return _features_problem(b, msg) or _counts_problem(msg.round, msg.version) or weights_problem(b, arrays)


def edge_metrics_problem(b: Bounds, msg: EdgeMetrics) -> str | None:
    if msg.collided > msg.vehicles or msg.uploaded > msg.generated or msg.discarded > msg.generated:
        return "counts_inconsistent"
    if msg.mean_velocity > b.v_max + _TOL:
        return "velocity_out_of_range"
    if msg.sim_time > b.max_sim_time:
        return "sim_time_out_of_range"
    return _counts_problem(msg.episode, msg.vehicles, msg.generated, msg.bytes_sent, msg.model_version)


def snapshot_problem(b: Bounds, msg: Snapshot) -> str | None:
    """A snapshot of another geometry would be drawn at the wrong scale; a vehicle outside the controlled path
    (entry at lane_length, exit past the last conflict point after at most one step) or faster than v_max is
    not one the interactor simulates."""
    if abs(msg.lane_length - b.lane_length) > _TOL or abs(msg.conflict_offset - b.conflict_offset) > _TOL:
        return "other_geometry"
    if msg.sim_time > b.max_sim_time:
        return "sim_time_out_of_range"
    rows = msg.rows()
    low = -(b.conflict_offset + b.v_max * 1.0) - _TOL  # a step of at most 1 s past the exit
    if rows.size and ((rows["position"] < low).any() or (rows["position"] > b.lane_length + _TOL).any()):
        return "position_out_of_range"
    if rows.size and ((rows["velocity"] < -_TOL).any() or (rows["velocity"] > b.v_max + _TOL).any()):
        return "velocity_out_of_range"
    return _counts_problem(msg.episode, msg.model_version, msg.global_version, msg.collided_total)


def decode_model(rejects, payload: bytes, cls, kind: str, shapes: Mapping[str, tuple[int, ...]], problem):
    """(message, weight arrays) of a model-carrying message that decodes, has the policy's shapes and passes
    ``problem(msg, arrays)`` (a reason code or None); otherwise None, refused and counted on `rejects`."""
    from common.codec import wire_to_arrays

    msg = rejects.decode(payload, cls, kind)
    if msg is None:
        return None
    try:
        arrays = wire_to_arrays(msg.weights, shapes)
    except ValueError as exc:  # CodecError: wrong names or shapes
        rejects.refuse(kind, getattr(exc, "reason", "wrong_shape"), exc)
        return None
    reason = problem(msg, arrays)
    if reason is not None:
        rejects.refuse(kind, reason, f"{kind} {getattr(msg, 'round', getattr(msg, 'version', ''))}")
        return None
    return msg, arrays
