"""The collision-avoidance rule, the expert that imitation learning copies (paper Section III-C).

Two variants (DESIGN.md §3, docs/DESIGN-CHOICES.md):

* ``paper`` — the safety value of Eqs. 8–11 from the nearest cyber-lane vehicle, turned into an
  acceleration by Eq. 12, with the authors' same-lane override near the entry. Kept literal, for
  comparison: it is not collision-free.
* ``default`` — a reservation expert: on entry each vehicle reserves the earliest time slot at its
  first conflict point (FCFS) that keeps ``slot_separation`` from every crossing vehicle's slots at
  both of its conflict points and ``lane_headway`` from its own lane's leader, then tracks it with a
  cruise-then-accelerate profile that crosses the conflict zone at v_max, under a same-lane safety
  bound (IDM's interaction term). This is the documented safety layer that makes it collision-free.

Everything is vectorized over (intersection, lane, slot) arrays.
"""

from __future__ import annotations

import numpy as np

from common.config import RuleParams, WorldParams
from vehicle_interactor.cyber_lane import CyberLane, FrontBack, cyber_lane, nearest_ahead, nearest_front_back
from vehicle_interactor.fleet import Fleet
from vehicle_interactor.geometry import FIRST_CROSS, SECOND_CROSS

MODES = ("rule", "model", "model+rule")


# ----------------------------------------------------------------------------- paper variant
def safety_value(fb: FrontBack, velocity: np.ndarray, rule: RuleParams) -> np.ndarray:
    """SV_j of Eq. 11: clip(SV_s + SV_t + SV_acc) from the nearest cyber-lane vehicle."""
    front_nearest = fb.d_front <= fb.d_back
    d_nearest = np.minimum(fb.d_front, fb.d_back)
    with np.errstate(divide="ignore", invalid="ignore", over="ignore"):
        sv_s = rule.beta_s * np.log(np.maximum(d_nearest, 1e-6) / rule.alpha_s)  # Eq. 8
        closing = np.where(front_nearest, velocity - fb.v_front, fb.v_back - velocity)
        ttc = np.where(closing > 0, d_nearest / closing, np.inf)
        sv_t = np.where(
            (ttc > 0) & (ttc < 1), -((rule.alpha_t / np.abs(np.tanh(ttc))) ** rule.beta_t), 2.0
        )  # Eq. 9 (|tanh| keeps a non-integer β_t real; equal for the paper's β_t = 2)
        ratio = np.minimum(np.maximum(fb.d_front, 1e-6) / rule.d_threshold, rule.alpha_acc)
        sv_acc = np.where(
            np.isfinite(fb.d_front), rule.lambda_acc * fb.a_front * rule.beta_acc * np.log(ratio), 0.0
        )  # Eq. 10
    total = np.nan_to_num(sv_s + sv_t + sv_acc, nan=rule.sv_min, posinf=rule.sv_max, neginf=rule.sv_min)
    return np.clip(total, rule.sv_min, rule.sv_max)


def paper_rule(fleet: Fleet, world: WorldParams, rule: RuleParams, view: CyberLane | None = None) -> np.ndarray:
    """Eqs. 8–12 plus the authors' same-lane override near the entry."""
    view = view if view is not None else cyber_lane(fleet, world.conflict_offset, rule.arrival_time_filter)
    lane = nearest_front_back(view, slice(0, fleet.capacity))
    out = np.zeros(fleet.position.shape)
    out[view.egos] = paper_action(
        nearest_front_back(view), lane.d_front, lane.d_back, fleet.velocity[view.egos], fleet.position[view.egos], world, rule
    )
    return out


def paper_action(
    fb: FrontBack,
    lane_front: np.ndarray,
    lane_back: np.ndarray,
    velocity: np.ndarray,
    position: np.ndarray,
    world: WorldParams,
    rule: RuleParams,
) -> np.ndarray:
    """The paper rule's action per ego from its cyber-lane neighbours `fb` and the distances to its
    own lane's nearest vehicles ahead and behind (the override's)."""
    action = safety_value(fb, velocity, rule) / rule.eta
    # Eq. 12 as DESIGN.md §3 reads it: made positive when the nearest vehicle is behind ego.
    action = np.where(fb.d_back < fb.d_front, np.abs(action), action)
    if rule.entry_override:
        threshold = (world.v_max - world.v_min) ** 2 / (4 * world.a_max) + 2.2
        near_entry = position > rule.entry_zone
        action = np.where(near_entry & (lane_back < threshold), world.a_max, action)
        action = np.where(near_entry & (lane_front < threshold), world.a_min, action)
    return np.clip(action, world.a_min, world.a_max)


# ----------------------------------------------------------------------------- default variant
def earliest_arrival(distance: float, v: float, a: float, v_max: float) -> float:
    """Time to cover `distance` from speed v accelerating at a up to v_max."""
    d_acc = (v_max**2 - v**2) / (2 * a)
    if d_acc >= distance:
        return (-v + np.sqrt(v * v + 2 * a * distance)) / a
    return (v_max - v) / a + (distance - d_acc) / v_max


def latest_arrival(distance: float, v: float, a: float, v_min: float, v_max: float) -> float:
    """Latest arrival at v_max: slow to v_min, cruise, accelerate to v_max just in time."""
    d_dec = (v**2 - v_min**2) / (2 * a)
    d_acc = (v_max**2 - v_min**2) / (2 * a)
    if d_dec + d_acc > distance:
        return earliest_arrival(distance, v, a, v_max)
    return (v - v_min) / a + (v_max - v_min) / a + (distance - d_dec - d_acc) / v_min


def reserved_times(fleet: Fleet, batch: np.ndarray, lanes: np.ndarray, world: WorldParams) -> tuple[np.ndarray, np.ndarray]:
    """Crossing traffic's slots at each (batch, lane)'s first and second conflict points, (n, K) (NaN = none)."""
    crossing_time = 2 * world.conflict_offset / world.v_max  # first → second conflict point at v_max
    at_first = fleet.plan_time[batch, FIRST_CROSS[lanes], :] + crossing_time  # their second conflict point
    at_second = fleet.plan_time[batch, SECOND_CROSS[lanes], :]  # their first conflict point
    return at_first, at_second


def plan_slots(
    fleet: Fleet, batch: np.ndarray, lanes: np.ndarray, now: float, world: WorldParams, rule: RuleParams
) -> tuple[np.ndarray, np.ndarray]:
    """Earliest feasible first-conflict-point time for a vehicle entering each (batch[i], lanes[i]) now.

    Returns (time, feasible); a vehicle whose slot would be later than it can arrive stays queued.
    Entries on lanes that do not cross (N->S with S->N, E->W with W->E) can be booked together.
    """
    distance = world.lane_length - world.conflict_offset
    lower = now + earliest_arrival(distance, world.v_init, rule.comfort_accel, world.v_max) + rule.plan_margin
    latest = now + latest_arrival(distance, world.v_init, rule.comfort_accel, world.v_min, world.v_max)
    shift = 2 * world.conflict_offset / world.v_max
    sep = rule.slot_separation
    at_first, at_second = reserved_times(fleet, batch, lanes, world)
    own = fleet.plan_time[batch, lanes, :]
    lane_min = np.max(np.where(np.isnan(own), -np.inf, own), axis=1, initial=-np.inf) + rule.lane_headway
    floor = np.maximum(lower, lane_min)
    candidates = np.concatenate([floor[:, None], at_first + sep, at_second - shift + sep], axis=1)
    candidates = np.where(np.isnan(candidates) | (candidates < floor[:, None]), np.inf, candidates)
    c = candidates[:, :, None]
    tol = 1e-9
    with np.errstate(invalid="ignore"):
        clash_first = np.abs(c - at_first[:, None, :]) < sep - tol
        clash_second = np.abs(c + shift - at_second[:, None, :]) < sep - tol
    ok = ~(clash_first | clash_second).any(axis=2) & np.isfinite(candidates)
    time = np.where(ok, candidates, np.inf).min(axis=1)
    return time, time <= latest


def same_lane_bound(fleet: Fleet, world: WorldParams, rule: RuleParams, view: CyberLane) -> np.ndarray:
    """Upper bound on acceleration behind the same-lane leader (IDM's interaction term); +inf if none.

    The leader is the nearest vehicle ahead among the cyber lane's own-lane candidates (its first K).
    """
    d_front, v_front = nearest_ahead(view, slice(0, fleet.capacity))
    v = fleet.velocity[view.egos]
    s = np.maximum(d_front - world.vehicle_length, 0.1)
    with np.errstate(invalid="ignore"):
        s_star = rule.follow_min_gap + np.maximum(
            0.0, v * rule.follow_time_gap + v * (v - v_front) / (2 * np.sqrt(world.a_max * -world.a_min))
        )
        bound = world.a_max * (1 - (s_star / s) ** 2)
    out = np.full(fleet.position.shape, np.inf)
    out[view.egos] = np.where(np.isfinite(d_front), bound, np.inf)
    return out


def reservation_rule(fleet: Fleet, now: float, world: WorldParams, rule: RuleParams, view: CyberLane) -> np.ndarray:
    """Track each vehicle's reserved slot: reach its first conflict point at plan_time doing v_max.

    The planned profile from here is "cruise at v_c, then accelerate at comfort_accel to v_max",
    which covers D = v_c·R + (v_max − v_c)²/(2a) in the R seconds left; solve for u = v_max − v_c.
    """
    a, vmax, vmin = rule.comfort_accel, world.v_max, world.v_min
    distance = fleet.position - world.conflict_offset
    remaining = fleet.plan_time - now
    tracking = (distance > 0) & np.isfinite(remaining)
    r = np.where(tracking, remaining, 0.0)
    slack = vmax * r - distance
    disc = r * r - 2 * slack / a
    with np.errstate(invalid="ignore"):
        u = np.where(slack <= 0, 0.0, np.where(disc < 0, a * r, a * (r - np.sqrt(np.maximum(disc, 0)))))
    u = np.clip(u, 0.0, vmax - vmin)
    accelerating = a * r <= u + a * world.dt
    v_target = np.where(tracking, vmax - u, vmax)
    feedforward = np.where(tracking & accelerating & (u > 0), a, 0.0)
    command = rule.tracking_gain * (v_target - fleet.velocity) + feedforward
    step = rule.jerk_limit * world.dt
    command = np.clip(command, fleet.last_action - step, fleet.last_action + step)
    command = np.minimum(command, same_lane_bound(fleet, world, rule, view))
    return np.clip(command, world.a_min, world.a_max)


# ----------------------------------------------------------------------------- dispatch
def rule_action(
    fleet: Fleet, now: float, world: WorldParams, rule: RuleParams, view: CyberLane | None = None
) -> np.ndarray:
    """The expert's acceleration for every slot (values in inactive slots are meaningless)."""
    view = view if view is not None else cyber_lane(fleet, world.conflict_offset, rule.arrival_time_filter)
    if rule.variant == "paper":
        return paper_rule(fleet, world, rule, view)
    return reservation_rule(fleet, now, world, rule, view)


def mix_actions(mode: str, rule_action_: np.ndarray | None, model_action: np.ndarray | None, epsilon: float) -> np.ndarray:
    """The executed action of each driving mode; ``model+rule`` is Eq. (weighted_operation)."""
    if mode == "rule":
        return rule_action_
    if mode == "model":
        return model_action
    if mode == "model+rule":
        return epsilon * model_action + (1 - epsilon) * rule_action_
    raise ValueError(f"unknown driving mode {mode!r}; expected one of {', '.join(MODES)}")
