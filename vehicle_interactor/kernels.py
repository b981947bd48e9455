"""The world step compiled (numba): entry and slot booking, cyber-lane state, the default rule,
Eq. 1, collisions and exit metrics in one loop over the vehicles instead of ~100 numpy passes.

Why: a step is a fixed number of vectorized numpy calls whatever the batch, so at one intersection
(~25 vehicles) almost all of its ~1 ms is per-call overhead. These kernels do the same arithmetic,
operation for operation, as the numpy reference functions they stand for, so a World stepped with
them is bit-for-bit the World stepped in numpy (tests/unit/test_kernels.py checks each kernel
against its reference on random scenes, and whole runs of both engines against each other):

* `admit`             — `World._enter_vehicles` / `_admit` with `rule.plan_slots`
* `observe`           — `cyber_lane.cyber_lane` + `cyber_lane_state`, `rule.reservation_rule`, and
                        for the paper rule `cyber_lane.nearest_front_back` (its Eqs. 8–12 stay numpy)
* `advance`           — `physics.kinematics`, `metrics.jerk_squared`, `physics.colliding`,
                        `metrics.count_new_collisions`, `metrics.count_exits` and the exits

Every kernel is a pure function of the arrays it is given except for the outputs it documents, which
it updates in place: the fleet's (B, 4, K) fields, the entry queues and the tally. Scalars of the
config travel in one float64 array (`params`, laid out by the P_* indices). Compiled code is cached
on disk (`cache=True`), so only the first process after an install pays the compilation.
"""

from __future__ import annotations

import numpy as np
from numba import njit

from common.config import DUCFConfig
from common.state_layout import FEATURES_PER_VEHICLE
from vehicle_interactor.geometry import CYBER_LANE_SOURCES, EGO_CP_SIGN, FIRST_CROSS, PROJECTION_SIGN, SECOND_CROSS, SOURCE_CP_SIGN
from vehicle_interactor.rule import earliest_arrival, latest_arrival

# --- the config's scalars, one float64 array --------------------------------------------------------
(
    P_OFFSET,
    P_LANE_LENGTH,
    P_ENTRY_GAP,
    P_V_INIT,
    P_V_MIN,
    P_V_MAX,
    P_A_MIN,
    P_A_MAX,
    P_DT,
    P_DT2,
    P_VEHICLE_LENGTH,
    P_COLLISION_D2,
    P_ROAD_LENGTH,
    P_EXIT_POSITION,
    P_EARLIEST,
    P_LATEST,
    P_PLAN_MARGIN,
    P_CROSS_TIME,
    P_SLOT_SEPARATION,
    P_SEPARATION_TOL,
    P_LANE_HEADWAY,
    P_COMFORT_ACCEL,
    P_TRACKING_GAIN,
    P_JERK_STEP,
    P_FOLLOW_MIN_GAP,
    P_FOLLOW_TIME_GAP,
    P_IDM_DENOMINATOR,
    P_ARRIVAL_FILTER,
    P_PAD_GAP,
    N_PARAMS,
) = range(30)


def world_params(config: DUCFConfig) -> np.ndarray:
    """The scalars the kernels read, each computed by the same expression as in the numpy code."""
    w, r = config.world, config.rule
    p = np.zeros(N_PARAMS)
    distance = w.lane_length - w.conflict_offset
    p[P_OFFSET] = w.conflict_offset
    p[P_LANE_LENGTH] = w.lane_length
    p[P_ENTRY_GAP] = w.entry_gap
    p[P_V_INIT] = w.v_init
    p[P_V_MIN] = w.v_min
    p[P_V_MAX] = w.v_max
    p[P_A_MIN] = w.a_min
    p[P_A_MAX] = w.a_max
    p[P_DT] = w.dt
    p[P_DT2] = w.dt**2
    p[P_VEHICLE_LENGTH] = w.vehicle_length
    p[P_COLLISION_D2] = w.collision_distance**2
    p[P_ROAD_LENGTH] = w.road_length
    p[P_EXIT_POSITION] = w.exit_position
    p[P_EARLIEST] = earliest_arrival(distance, w.v_init, r.comfort_accel, w.v_max)
    p[P_LATEST] = latest_arrival(distance, w.v_init, r.comfort_accel, w.v_min, w.v_max)
    p[P_PLAN_MARGIN] = r.plan_margin
    p[P_CROSS_TIME] = 2 * w.conflict_offset / w.v_max
    p[P_SLOT_SEPARATION] = r.slot_separation
    p[P_SEPARATION_TOL] = r.slot_separation - 1e-9
    p[P_LANE_HEADWAY] = r.lane_headway
    p[P_COMFORT_ACCEL] = r.comfort_accel
    p[P_TRACKING_GAIN] = r.tracking_gain
    p[P_JERK_STEP] = r.jerk_limit * w.dt
    p[P_FOLLOW_MIN_GAP] = r.follow_min_gap
    p[P_FOLLOW_TIME_GAP] = r.follow_time_gap
    p[P_IDM_DENOMINATOR] = 2 * np.sqrt(w.a_max * -w.a_min)
    p[P_ARRIVAL_FILTER] = np.nan if r.arrival_time_filter is None else r.arrival_time_filter
    p[P_PAD_GAP] = config.state.pad_gap
    return p


# --- numpy's elementwise semantics -------------------------------------------------------------------
@njit(cache=True)
def _clip(x, lo, hi):
    """np.clip on floats: min(max(x, lo), hi), NaN propagating."""
    if np.isnan(x):
        return x
    x = x if x > lo else lo
    return x if x < hi else hi


@njit(cache=True)
def _maximum(a, b):
    """np.maximum on floats."""
    if np.isnan(a):
        return a
    return a if a >= b else b


@njit(cache=True)
def _minimum(a, b):
    """np.minimum on floats."""
    if np.isnan(a):
        return a
    return a if a <= b else b


@njit(cache=True)
def _pairwise_block(values, start, n):
    """numpy's pairwise summation of a block of n ≤ 128 values: 8 running sums, then the rest."""
    if n < 8:
        res = 0.0
        for i in range(start, start + n):
            res += values[i]
        return res
    r0, r1, r2, r3 = values[start], values[start + 1], values[start + 2], values[start + 3]
    r4, r5, r6, r7 = values[start + 4], values[start + 5], values[start + 6], values[start + 7]
    i = 8
    while i < n - n % 8:
        j = start + i
        r0 += values[j]
        r1 += values[j + 1]
        r2 += values[j + 2]
        r3 += values[j + 3]
        r4 += values[j + 4]
        r5 += values[j + 5]
        r6 += values[j + 6]
        r7 += values[j + 7]
        i += 8
    res = ((r0 + r1) + (r2 + r3)) + ((r4 + r5) + (r6 + r7))
    while i < n:
        res += values[start + i]
        i += 1
    return res


@njit(cache=True)
def _pairwise_sum(values):
    """What numpy's `.sum()` gives on a contiguous row (pairwise summation), so that tallies are bit for
    bit those of metrics.count_exits. numpy halves rows longer than 128 (at multiples of 8) and adds
    the halves; done here with an explicit stack (numba's on-disk cache mishandles recursion)."""
    todo_start = np.empty(64, dtype=np.int64)
    todo_n = np.empty(64, dtype=np.int64)
    todo_split = np.zeros(64, dtype=np.bool_)  # True: both halves are summed, add them
    sums = np.empty(64)
    top, n_sums = 1, 0
    todo_start[0], todo_n[0] = 0, values.size
    while top:
        top -= 1
        start, n = todo_start[top], todo_n[top]
        if todo_split[top]:
            todo_split[top] = False
            n_sums -= 1
            sums[n_sums - 1] = sums[n_sums - 1] + sums[n_sums]
        elif n <= 128:
            sums[n_sums] = _pairwise_block(values, start, n)
            n_sums += 1
        else:
            half = n // 2
            half -= half % 8
            todo_split[top] = True
            todo_start[top + 1], todo_n[top + 1] = start + half, n - half
            todo_start[top + 2], todo_n[top + 2] = start, half
            top += 3
    return sums[0]


@njit(cache=True)
def used_slots(active):
    """Fleet.used_slots: 1 + the highest active slot index over the batch (0 when empty)."""
    b_n, lanes, k_n = active.shape
    for j in range(k_n - 1, -1, -1):
        for b in range(b_n):
            for lane in range(lanes):
                if active[b, lane, j]:
                    return j + 1
    return 0


# --- entry ---------------------------------------------------------------------------------------------
@njit(cache=True)
def plan_slot(plan_time, b, lane, now, params):
    """rule.plan_slots for one entry (b, lane): (earliest feasible first-conflict-point time, feasible)."""
    k_n = plan_time.shape[2]
    lower = now + params[P_EARLIEST] + params[P_PLAN_MARGIN]
    latest = now + params[P_LATEST]
    shift = params[P_CROSS_TIME]
    sep = params[P_SLOT_SEPARATION]
    tol_sep = params[P_SEPARATION_TOL]
    first, second = FIRST_CROSS[lane], SECOND_CROSS[lane]
    lane_max = -np.inf
    for j in range(k_n):
        t = plan_time[b, lane, j]
        if not np.isnan(t) and t > lane_max:
            lane_max = t
    floor = _maximum(lower, lane_max + params[P_LANE_HEADWAY])
    best = np.inf
    for c_i in range(2 * k_n + 1):
        if c_i == 0:
            c = floor
        elif c_i <= k_n:
            c = plan_time[b, first, c_i - 1] + params[P_CROSS_TIME] + sep
        else:
            c = plan_time[b, second, c_i - 1 - k_n] - shift + sep
        if np.isnan(c) or c < floor or not np.isfinite(c) or c >= best:
            continue  # (a candidate no earlier than the best one so far cannot lower the minimum)
        clash = False
        for j in range(k_n):
            if abs(c - (plan_time[b, first, j] + params[P_CROSS_TIME])) < tol_sep or abs(c + shift - plan_time[b, second, j]) < tol_sep:
                clash = True
                break
        if not clash:
            best = c
    return best, best <= latest


@njit(cache=True)
def admit(
    active, position, velocity, acceleration, last_action, vehicle_id, arrival_time, entry_time, steps, jerk_sq_sum, collided, plan_time,
    queue_time, queue_id, queue_head, queue_count, entered, now, params, reserve,
):  # fmt: skip
    """World._enter_vehicles: move every ready queue head into a free slot of its lane (booking a slot
    first when `reserve`, the default rule; an infeasible booking leaves it queued).

    Updates the fleet fields, the queues and `entered` (tally.vehicles); returns how many entered, or
    −1, without changing anything, when a ready lane has no free slot: grow the fleet and call again.
    """
    b_n, lanes, k_n = active.shape
    q_n = queue_time.shape[2]
    limit = params[P_LANE_LENGTH] - params[P_ENTRY_GAP]
    ready = np.zeros((b_n, lanes), dtype=np.bool_)
    for b in range(b_n):
        for lane in range(lanes):
            if queue_count[b, lane] == 0:
                continue
            last, full = -np.inf, True
            for j in range(k_n):
                if active[b, lane, j]:
                    last = _maximum(position[b, lane, j], last)
                else:
                    full = False
            if last <= limit:
                if full:
                    return -1
                ready[b, lane] = True
    admitted = 0
    for group in range(2):  # non-crossing lanes (0, 1) then (2, 3): the second sees the first's bookings
        for b in range(b_n):
            for lane in (2 * group, 2 * group + 1):
                if not ready[b, lane]:
                    continue
                plan = np.nan
                if reserve:
                    plan, feasible = plan_slot(plan_time, b, lane, now, params)
                    if not feasible:
                        continue
                slot = 0
                while active[b, lane, slot]:
                    slot += 1
                head = queue_head[b, lane]
                active[b, lane, slot] = True
                position[b, lane, slot] = params[P_LANE_LENGTH]
                velocity[b, lane, slot] = params[P_V_INIT]
                acceleration[b, lane, slot] = 0.0
                last_action[b, lane, slot] = 0.0
                vehicle_id[b, lane, slot] = queue_id[b, lane, head]
                arrival_time[b, lane, slot] = queue_time[b, lane, head]
                entry_time[b, lane, slot] = now
                steps[b, lane, slot] = 0
                jerk_sq_sum[b, lane, slot] = 0.0
                collided[b, lane, slot] = False
                plan_time[b, lane, slot] = plan
                queue_head[b, lane] = (head + 1) % q_n
                queue_count[b, lane] -= 1
                entered[b] += 1
                admitted += 1
    return admitted


# --- state and rule ------------------------------------------------------------------------------------
@njit(cache=True)
def _float_bits(x, scratch_f, scratch_i):
    scratch_f[0] = x
    return scratch_i[0]


@njit(cache=True)
def observe(active, position, velocity, acceleration, last_action, plan_time, now, params, n_neighbors, want_state, paper):
    """Every active vehicle's view of its cyber lane, in `np.nonzero(active)` order.

    Returns (k, egos, state, rule, front_back):
    * k — Fleet.used_slots, the width the numpy step works on;
    * egos — (3, N) int64: intersection, lane and slot of each ego;
    * state — cyber_lane_state, (N, 4·(1+n)) float32 (N × 0 unless `want_state`);
    * rule — reservation_rule's action of each ego (the default rule; zeros when `paper`);
    * front_back — (N, 7) when `paper`, else (0, 7): nearest_front_back over the whole cyber lane
      (d_front, d_back, v_front, v_back, a_front) and over ego's lane (d_front, d_back).
    The neighbours are chosen exactly as smallest_per_row does (the same packed keys), so ties break alike.
    """
    b_n, lanes, cap = active.shape
    k = used_slots(active)
    n_egos = 0
    for b in range(b_n):
        for lane in range(lanes):
            for j in range(k):
                if active[b, lane, j]:
                    n_egos += 1
    egos = np.empty((3, n_egos), dtype=np.int64)
    width = FEATURES_PER_VEHICLE * (1 + n_neighbors)
    state = np.empty((n_egos if want_state else 0, width), dtype=np.float32)
    rule = np.zeros(n_egos)
    front_back = np.empty((n_egos if paper else 0, 7))
    if n_egos == 0:
        return k, egos, state, rule, front_back
    # smallest_per_row's keys: the float's bits with the column index in the lowest `bits` bits
    m = 3 * k
    bits = 1
    while (1 << bits) < m:  # max(1, (m - 1).bit_length())
        bits += 1
    scratch_f = np.empty(1)
    scratch_i = scratch_f.view(np.int64)
    inf_key = (_float_bits(np.inf, scratch_f, scratch_i) >> bits) << bits
    filter_s = params[P_ARRIVAL_FILTER]
    use_filter = not np.isnan(filter_s)
    offset = params[P_OFFSET]
    shifts = PROJECTION_SIGN * offset
    ego_cp = EGO_CP_SIGN * offset
    source_cp = SOURCE_CP_SIGN * offset
    # the candidates of one (intersection, lane): its own slots, then its first- and second-cross lanes
    c_col = np.empty(m, dtype=np.int64)
    c_src = np.empty(m, dtype=np.int64)
    c_proj = np.empty(m)
    c_vel = np.empty(m)
    c_acc = np.empty(m)
    c_act = np.empty(m)
    top_key = np.empty(n_neighbors, dtype=np.int64)
    top_cand = np.empty(n_neighbors, dtype=np.int64)
    row = 0
    for b in range(b_n):
        for lane in range(lanes):
            n_cand = 0
            for s_i in range(3):
                src = CYBER_LANE_SOURCES[lane, s_i]
                for j in range(k):
                    if active[b, src, j]:
                        c_col[n_cand] = s_i * k + j
                        c_src[n_cand] = s_i
                        c_proj[n_cand] = position[b, src, j] + shifts[s_i]
                        c_vel[n_cand] = velocity[b, src, j]
                        c_acc[n_cand] = acceleration[b, src, j]
                        c_act[n_cand] = last_action[b, src, j]
                        n_cand += 1
            for slot in range(k):
                if not active[b, lane, slot]:
                    continue
                ego_pos, ego_v = position[b, lane, slot], velocity[b, lane, slot]
                egos[0, row], egos[1, row], egos[2, row] = b, lane, slot
                n_top = 0
                ahead_d, ahead_v = np.inf, np.nan  # same-lane leader (default rule)
                fd, fv, fa, bd, bv = np.inf, np.nan, 0.0, np.inf, np.nan  # whole cyber lane (paper)
                lfd, lbd = np.inf, np.inf  # own lane (paper's entry override)
                for c in range(n_cand):
                    s_i = c_src[c]
                    if s_i == 0 and c_col[c] == slot:
                        continue  # ego itself
                    gap = c_proj[c] - ego_pos
                    if use_filter and s_i > 0:
                        raw = c_proj[c] - shifts[s_i]
                        t_ego = (ego_pos - ego_cp[s_i]) / ego_v
                        t_cand = (raw - source_cp[s_i]) / c_vel[c]
                        if not abs(t_ego - t_cand) <= filter_s:
                            continue
                    if gap <= 0:
                        if s_i == 0 and -gap < ahead_d:
                            ahead_d, ahead_v = -gap, c_vel[c]
                        if paper:
                            if -gap < fd:
                                fd, fv, fa = -gap, c_vel[c], c_acc[c]
                            if s_i == 0 and -gap < lfd:
                                lfd = -gap
                    elif paper:
                        if gap < bd:
                            bd, bv = gap, c_vel[c]
                        if s_i == 0 and gap < lbd:
                            lbd = gap
                    if want_state:  # insert into the n smallest keys, kept sorted
                        key = ((_float_bits(abs(gap), scratch_f, scratch_i) >> bits) << bits) | c_col[c]
                        if n_top < n_neighbors:
                            n_top += 1
                        elif key >= top_key[n_top - 1]:
                            continue
                        i = n_top - 1
                        while i > 0 and top_key[i - 1] > key:
                            top_key[i], top_cand[i] = top_key[i - 1], top_cand[i - 1]
                            i -= 1
                        top_key[i], top_cand[i] = key, c
                if want_state:
                    state[row, 0] = ego_pos
                    state[row, 1] = ego_v
                    state[row, 2] = acceleration[b, lane, slot]
                    state[row, 3] = last_action[b, lane, slot]
                    for i in range(n_neighbors):
                        o = FEATURES_PER_VEHICLE * (1 + i)
                        if i < n_top and ((top_key[i] >> bits) << bits) < inf_key:
                            c = top_cand[i]
                            state[row, o] = c_proj[c] - ego_pos
                            state[row, o + 1] = c_vel[c]
                            state[row, o + 2] = c_acc[c]
                            state[row, o + 3] = c_act[c]
                        else:
                            state[row, o] = params[P_PAD_GAP]
                            state[row, o + 1] = 0.0
                            state[row, o + 2] = 0.0
                            state[row, o + 3] = 0.0
                if paper:
                    front_back[row, 0], front_back[row, 1], front_back[row, 2] = fd, bd, fv
                    front_back[row, 3], front_back[row, 4] = bv, fa
                    front_back[row, 5], front_back[row, 6] = lfd, lbd
                else:
                    rule[row] = _reservation(
                        ego_pos, ego_v, last_action[b, lane, slot], plan_time[b, lane, slot], ahead_d, ahead_v, now, params
                    )
                row += 1
    return k, egos, state, rule, front_back


@njit(cache=True)
def _reservation(position, v, last_action, plan_time, d_front, v_front, now, params):
    """rule.reservation_rule with rule.same_lane_bound for one vehicle."""
    a, vmax, vmin = params[P_COMFORT_ACCEL], params[P_V_MAX], params[P_V_MIN]
    distance = position - params[P_OFFSET]
    remaining = plan_time - now
    tracking = distance > 0 and np.isfinite(remaining)
    r = remaining if tracking else 0.0
    slack = vmax * r - distance
    disc = r * r - 2 * slack / a
    if slack <= 0:
        u = 0.0
    elif disc < 0:
        u = a * r
    else:
        u = a * (r - np.sqrt(_maximum(disc, 0.0)))
    u = _clip(u, 0.0, vmax - vmin)
    accelerating = a * r <= u + a * params[P_DT]
    v_target = vmax - u if tracking else vmax
    feedforward = a if (tracking and accelerating and u > 0) else 0.0
    command = params[P_TRACKING_GAIN] * (v_target - v) + feedforward
    step = params[P_JERK_STEP]
    command = _clip(command, last_action - step, last_action + step)
    if np.isfinite(d_front):  # same_lane_bound, IDM's interaction term
        s = _maximum(d_front - params[P_VEHICLE_LENGTH], 0.1)
        s_star = params[P_FOLLOW_MIN_GAP] + _maximum(
            0.0, v * params[P_FOLLOW_TIME_GAP] + v * (v - v_front) / params[P_IDM_DENOMINATOR]
        )
        q = s_star / s
        command = _minimum(command, params[P_A_MAX] * (1 - q * q))
    return _clip(command, params[P_A_MIN], params[P_A_MAX])


# --- Eq. 1, collisions, exits ----------------------------------------------------------------------------
@njit(cache=True)
def advance(
    active, position, velocity, acceleration, last_action, steps, jerk_sq_sum, collided, arrival_time, plan_time,
    egos, action, k, now, params, tally_collided, tally_completed, tally_velocity, tally_jerk, tally_jerk_per_step, exited,
):  # fmt: skip
    """One step of Eq. 1 for every ego under `action` (its rows), then collisions and exits at `now` (the
    time after the step), as World._act's update and World._collide_and_exit do on the first k slots.

    Updates the fleet fields, the tally arrays, and `exited` ((B, 4, K) bool: who left this step).
    """
    dt, dt2 = params[P_DT], params[P_DT2]
    a_min, a_max, v_min, v_max = params[P_A_MIN], params[P_A_MAX], params[P_V_MIN], params[P_V_MAX]
    for row in range(egos.shape[1]):
        b, lane, slot = egos[0, row], egos[1, row], egos[2, row]
        command = action[row]
        if np.isnan(command):
            command = 0.0
        command = _clip(command, a_min, a_max)
        v = velocity[b, lane, slot]
        new_v = _clip(v + command * dt, v_min, v_max)
        effective = (new_v - v) / dt
        position[b, lane, slot] = position[b, lane, slot] - v * dt - 0.5 * effective * dt2
        jerk = (effective - acceleration[b, lane, slot]) / dt
        velocity[b, lane, slot] = new_v
        acceleration[b, lane, slot] = effective
        last_action[b, lane, slot] = command
        jerk_sq_sum[b, lane, slot] += jerk * jerk
        steps[b, lane, slot] += 1
    b_n, lanes, cap = active.shape
    d2, offset = params[P_COLLISION_D2], params[P_OFFSET]
    hit = np.zeros((lanes, k), dtype=np.bool_)
    row_values = np.zeros(lanes * k)
    for b in range(b_n):
        hit[:] = False
        exited[b] = False
        for lane in range(lanes):  # same lane
            for i in range(k):
                if not active[b, lane, i]:
                    continue
                for j in range(k):
                    if j != i and active[b, lane, j]:
                        d = position[b, lane, i] - position[b, lane, j]
                        if d * d < d2:
                            hit[lane, i] = True
                            break
        for lane in range(lanes):  # lane's first conflict point, against the lane meeting it there
            other = FIRST_CROSS[lane]
            for i in range(k):
                if not active[b, lane, i]:
                    continue
                d_lane = position[b, lane, i] - offset
                d_lane2 = d_lane * d_lane
                if d_lane2 >= d2:
                    continue  # too far from the point whoever the other is
                for j in range(k):
                    if active[b, other, j]:
                        d_other = position[b, other, j] + offset
                        if d_lane2 + d_other * d_other < d2:
                            hit[lane, i] = True
                            hit[other, j] = True
        n_exit = 0
        for lane in range(lanes):
            for i in range(k):
                if hit[lane, i]:
                    if not collided[b, lane, i]:
                        tally_collided[b] += 1
                    collided[b, lane, i] = True
                if active[b, lane, i] and position[b, lane, i] < params[P_EXIT_POSITION]:
                    exited[b, lane, i] = True
                    n_exit += 1
        if n_exit == 0:
            continue
        tally_completed[b] += n_exit
        # the three sums of metrics.count_exits, each over the intersection's (4, k) row in numpy's order
        for which in range(3):
            for lane in range(lanes):
                for i in range(k):
                    value = 0.0
                    if exited[b, lane, i]:
                        if which == 0:
                            value = params[P_ROAD_LENGTH] / (now - arrival_time[b, lane, i])
                        elif which == 1:
                            value = jerk_sq_sum[b, lane, i]
                        else:
                            value = jerk_sq_sum[b, lane, i] / max(steps[b, lane, i], 1)
                    row_values[lane * k + i] = value
            total = _pairwise_sum(row_values)
            if which == 0:
                tally_velocity[b] += total
            elif which == 1:
                tally_jerk[b] += total
            else:
                tally_jerk_per_step[b] += total
        for lane in range(lanes):
            for i in range(k):
                if exited[b, lane, i]:
                    active[b, lane, i] = False
                    plan_time[b, lane, i] = np.nan
