"""The collision-avoidance rule, the expert that imitation learning copies (paper Section III-C).

Two variants (docs/ARCHITECTURE.md, "World"; docs/DESIGN-CHOICES.md, "The rule"):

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

MODES = ("rule", "model", "model+rule", "dagger")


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
    # Eq. 12 as docs/ARCHITECTURE.md, "World", reads it: made positive when the nearest vehicle is behind ego.
    action = np.where(fb.d_back < fb.d_front, np.abs(action), action)
    if rule.entry_override:
        threshold = (world.v_max - world.v_min) ** 2 / (4 * world.a_max) + 2.2
        near_entry = position > rule.entry_zone
        action = np.where(near_entry & (lane_back < threshold), world.a_max, action)
        action = np.where(near_entry & (lane_front < threshold), world.a_min, action)
    return np.clip(action, world.a_min, world.a_max)


# ----------------------------------------------------------------------------- default variant
def earliest_arrival(distance, v, a: float, v_max: float):
    """Time to cover `distance` from speed v accelerating at a up to v_max (vectorized over distance, v)."""
    distance, v = np.asarray(distance, dtype=float), np.asarray(v, dtype=float)
    d_acc = (v_max**2 - v**2) / (2 * a)
    with np.errstate(invalid="ignore"):
        while_accelerating = (-v + np.sqrt(np.maximum(v * v + 2 * a * distance, 0.0))) / a
    return np.where(d_acc >= distance, while_accelerating, (v_max - v) / a + (distance - d_acc) / v_max)


def latest_arrival(distance, v, a: float, v_min: float, v_max: float):
    """Latest arrival at v_max: slow to v_min, cruise, accelerate to v_max just in time (vectorized)."""
    distance, v = np.asarray(distance, dtype=float), np.asarray(v, dtype=float)
    d_dec = (v**2 - v_min**2) / (2 * a)
    d_acc = (v_max**2 - v_min**2) / (2 * a)
    cruising = (v - v_min) / a + (v_max - v_min) / a + (distance - d_dec - d_acc) / v_min
    return np.where(d_dec + d_acc > distance, earliest_arrival(distance, v, a, v_max), cruising)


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


def idm_bound(d_front: np.ndarray, v: np.ndarray, v_front: np.ndarray, world: WorldParams, rule: RuleParams) -> np.ndarray:
    """Upper bound on acceleration behind a leader d_front ahead (IDM's interaction term); +inf with none."""
    s = np.maximum(d_front - world.vehicle_length, 0.1)
    with np.errstate(invalid="ignore"):
        s_star = rule.follow_min_gap + np.maximum(
            0.0, v * rule.follow_time_gap + v * (v - v_front) / (2 * np.sqrt(world.a_max * -world.a_min))
        )
        bound = world.a_max * (1 - (s_star / s) ** 2)
    return np.where(np.isfinite(d_front), bound, np.inf)


def same_lane_bound(fleet: Fleet, world: WorldParams, rule: RuleParams, view: CyberLane) -> np.ndarray:
    """:func:`idm_bound` behind the same-lane leader, for every slot; +inf if none.

    The leader is the nearest vehicle ahead among the cyber lane's own-lane candidates (its first K).
    """
    d_front, v_front = nearest_ahead(view, slice(0, fleet.capacity))
    out = np.full(fleet.position.shape, np.inf)
    out[view.egos] = idm_bound(d_front, fleet.velocity[view.egos], v_front, world, rule)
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
    """The executed action of each driving mode; ``model+rule`` is Eq. (weighted_operation). ``dagger``
    executes the model's action here; :func:`dagger_actions` then hands vehicles back to the rule."""
    if mode == "rule":
        return rule_action_
    if mode in ("model", "dagger"):
        return model_action
    if mode == "model+rule":
        return epsilon * model_action + (1 - epsilon) * rule_action_
    raise ValueError(f"unknown driving mode {mode!r}; expected one of {', '.join(MODES)}")


# ----------------------------------------------------------------------------- learning from visited states
def model_driven(vehicle_id: np.ndarray, share: float) -> np.ndarray:
    """Which vehicles the model drives for their whole trip: a fixed pseudo-random `share` of vehicle ids
    (the same vehicle stays with the same driver as the share grows), so trajectories are the model's own."""
    fraction = (np.asarray(vehicle_id, dtype=np.uint64) * np.uint64(0x9E3779B97F4A7C15) >> np.uint64(40)) / float(1 << 24)
    return fraction < share


def own_lane_leader(fleet: Fleet, egos: tuple[np.ndarray, np.ndarray, np.ndarray]) -> tuple[np.ndarray, np.ndarray]:
    """Distance to, and velocity of, each ego's nearest same-lane vehicle ahead; inf / 0 if none."""
    b, lane, slot = egos
    ego = fleet.position[b, lane, slot][:, None]
    others = fleet.position[b, lane]
    d = np.where(fleet.active[b, lane] & (others < ego), ego - others, np.inf)
    i = np.argmin(d, axis=1) if d.size else np.zeros(0, dtype=int)
    rows = np.arange(i.size)
    return d[rows, i], np.where(np.isfinite(d[rows, i]), fleet.velocity[b, lane][rows, i], 0.0)


def shield_breaks(a_model: np.ndarray, a_rule: np.ndarray, position: np.ndarray, velocity: np.ndarray,
                  plan_time: np.ndarray, now: float, lead_gap: np.ndarray, lead_velocity: np.ndarray,
                  world: WorldParams, rule: RuleParams) -> np.ndarray:
    """Where the rule takes a model-driven vehicle over for this step (the safety fallback):

    * headway: the model's action exceeds the IDM bound behind the same-lane leader;
    * reservation: one step under the action, the vehicle could no longer reach its first conflict point
      within ``rule.shield_slot_tolerance`` of its slot at the plan's comfortable rate (too late even
      accelerating, or too early even slowing to v_min);
    * the conflict zone itself (from ``rule.shield_zone_margin`` before the first conflict point until the
      vehicle has left the second): the reservation assumes it is crossed at v_max;
    * deviation: the action differs from the rule's by more than ``rule.shield_max_deviation``, as in
      SafeDAgger (the expert takes over where the novice strays from it); measured: the other three alone
      still let a badly trained model collide.
    """
    dt = world.dt
    headway = a_model > idm_bound(lead_gap, velocity, lead_velocity, world, rule)
    v1 = np.clip(velocity + a_model * dt, world.v_min, world.v_max)
    distance = position - v1 * dt - world.conflict_offset
    remaining = plan_time - (now + dt)
    tracking = np.isfinite(plan_time) & (distance > 0)
    d = np.where(tracking, distance, 1.0)
    a = rule.comfort_accel  # the plan's own rate: the rule keeps full braking/acceleration in hand to recover
    too_late = earliest_arrival(d, v1, a, world.v_max) > remaining + rule.shield_slot_tolerance
    too_early = latest_arrival(d, v1, a, world.v_min, world.v_max) < remaining - rule.shield_slot_tolerance
    in_zone = (position <= world.conflict_offset + rule.shield_zone_margin) & (position >= world.exit_position)
    strays = np.abs(a_model - a_rule) > rule.shield_max_deviation
    return headway | (tracking & (too_late | too_early)) | in_zone | strays


def dagger_actions(a_model: np.ndarray, a_rule: np.ndarray, driven: np.ndarray, breaks: np.ndarray | None) -> np.ndarray:
    """The executed action of mode ``dagger``: the model's where it drives and the shield lets it, else the rule's."""
    use_model = driven if breaks is None else driven & ~breaks
    return np.where(use_model, a_model, a_rule)
