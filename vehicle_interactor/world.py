"""A batch of intersections stepped together: arrivals, entry, state, action, Eq. 1, collisions, exits.

`World.step` reads top to bottom as one step of the simulation: `observe` (arrivals, entry, every
controlled vehicle's state and the rule's action), the driving mode's choice of action, `advance`
(Eq. 1, collisions, exits). `observe` and `advance` are public so that an outside controller (the
PettingZoo and Gymnasium environments of `vehicle_interactor.env`) can give some vehicles their
accelerations through the same action path as the driving modes. Everything heavy is a pure function
over (intersection, lane, slot) arrays from this package (`cyber_lane`, `rule`, `physics`, `metrics`);
the World only keeps the state. Each vehicle's state has the layout of `common.state_layout`
(`state.features`). Two engines step it: ``numpy`` calls those functions (the reference, easy to read),
``compiled`` calls their compiled equivalents in `kernels`, which give the same results bit for bit in a
fraction of the time (tests/unit/test_kernels.py). A World steps :data:`DEFAULT_ENGINE` (``compiled``)
unless told otherwise, so `ducf sim`/`eval`, the experiments, the benchmarks and the environments run
compiled; the one caller that says otherwise is the vehicle daemon, which passes its config's
`vehicle.engine`, ``numpy`` by default (a smaller process: numba is never imported;
docs/DESIGN-CHOICES.md, "Engine of the vehicle interactor.").
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from common.config import ENGINES, DUCFConfig
from common.state_layout import FEATURES_PER_VEHICLE, STATE_DIM
from vehicle_interactor.arrivals import ArrivalProcess
from vehicle_interactor.cyber_lane import FrontBack, cyber_lane, cyber_lane_state, reservation_features
from vehicle_interactor.fleet import Fleet
from vehicle_interactor.geometry import N_LANES
from vehicle_interactor.metrics import Tally, count_entries, count_exits, count_new_collisions, jerk_squared, summarize
from vehicle_interactor.physics import colliding, kinematics, vehicle_xy
from vehicle_interactor.rule import (MODES, dagger_actions, mix_actions, model_driven, own_lane_leader, paper_action,
                                     plan_slots, rule_action, shield_breaks)

Model = Callable[[np.ndarray], np.ndarray]  # states (n, 24) → accelerations (n,)
NON_CROSSING_GROUPS = ((0, 1), (2, 3))  # opposite lanes: their entries never constrain each other
DEFAULT_ENGINE = "compiled"  # of a World built in-process; the vehicle daemon passes its own `vehicle.engine`
DRIVER_RULE, DRIVER_MODEL, DRIVER_FALLBACK = 0, 1, 2  # who chose a vehicle's action (common.messages.SNAPSHOT_DRIVERS)


@dataclass
class StepExperience:
    """What each controlled vehicle saw and did in one step (flat over vehicles)."""

    intersection: np.ndarray  # (n,) int
    vehicle_id: np.ndarray  # (n,) int64
    state: np.ndarray | None  # (n, 24) float32; None from observe(want_state=False)
    rule_action: np.ndarray  # (n,)
    model_action: np.ndarray | None  # (n,) or None when no model ran
    time: float
    lane: np.ndarray | None = None  # (n,) int, set by observe()


@dataclass
class StepOutcome:
    """What `World.advance` did to each vehicle of the observation it acted on, row for row."""

    where: tuple[np.ndarray, np.ndarray, np.ndarray]  # (intersection, lane, slot); entries reuse slots at the next observe
    position: np.ndarray  # (n,) m, after the step
    velocity: np.ndarray  # (n,) m/s
    acceleration: np.ndarray  # (n,) effective, m/s²
    command: np.ndarray  # (n,) the executed action, clipped to [a_min, a_max]
    jerk: np.ndarray  # (n,) (acceleration − acceleration before) / T, m/s³: what the discomfort metric squares
    collided: np.ndarray  # (n,) bool: in a collision at least once, this step included
    new_collision: np.ndarray  # (n,) bool: first collision in this step
    exited: np.ndarray  # (n,) bool: passed the exit in this step; the world no longer controls it


@dataclass
class _Pending:
    """An observation waiting for its actions: who the rows are, on which fleet (numpy: the used slots)."""

    now: float
    k: int  # Fleet.used_slots at the observation
    egos: tuple[np.ndarray, np.ndarray, np.ndarray]
    fleet: Fleet
    raw_egos: np.ndarray | None = None  # compiled engine: the kernels' (3, n) int64 egos


class World:
    """Intersections b = 0…B−1 at `densities[b]` veh/lane/hour; intersection b draws from seed (seed, b),
    or from (seeds[b], 0) when `seed` is a sequence, so one batch reproduces the same runs one by one.
    `engine` is one of :data:`ENGINES`, :data:`DEFAULT_ENGINE` unless given; both give the same runs."""

    def __init__(
        self,
        config: DUCFConfig,
        densities: Sequence[float],
        seed: int | Sequence[int] = 0,
        capacity: int = 16,
        record_trajectory: bool = False,
        engine: str = DEFAULT_ENGINE,
    ):
        if engine not in ENGINES:
            raise ValueError(f"unknown engine {engine!r}; expected one of {', '.join(ENGINES)}")
        densities = np.asarray(densities, dtype=float)
        if densities.ndim != 1 or densities.size == 0:
            raise ValueError("densities must be a non-empty list")
        if (densities < 0).any() or not np.isfinite(densities).all():
            raise ValueError(f"densities must be finite and ≥ 0 veh/lane/hour, got {densities.tolist()}")
        self.config = config
        self.world_params, self.rule = config.world, config.rule
        self.densities = densities
        b = densities.size
        seeds = [[int(seed), i] for i in range(b)] if np.isscalar(seed) else [[int(s), 0] for s in seed]
        if len(seeds) != b:
            raise ValueError("one seed per intersection is needed")
        self.arrivals = ArrivalProcess(
            densities, [np.random.default_rng(np.random.SeedSequence(s)) for s in seeds], self.world_params.headway_floor
        )
        self.engine = engine
        self.fleet = Fleet.empty(b, capacity)
        self.exited = np.zeros(self.fleet.active.shape, dtype=bool)  # compiled engine: who left this step
        self.kernels = self.params = None
        if engine == "compiled":  # numba is imported by the compiled engine only: ~100 MB a process
            from vehicle_interactor import kernels

            self.kernels, self.params = kernels, kernels.world_params(config)
        self.queued = 0  # arrivals waiting in all entry queues
        self.queue_time = np.zeros((b, N_LANES, 8))
        self.queue_id = np.zeros((b, N_LANES, 8), dtype=np.int64)
        self.queue_head = np.zeros((b, N_LANES), dtype=np.int64)
        self.queue_count = np.zeros((b, N_LANES), dtype=np.int64)
        self.next_id = np.zeros(b, dtype=np.int64)
        self.tally = Tally.zeros(b)
        self.step_index = 0
        self.vehicle_steps = 0
        self.shield_stats = [0, 0, 0]  # mode dagger: model-driven vehicle steps, all vehicle steps, shield take-overs
        self.trajectory: list[np.ndarray] | None = [] if record_trajectory else None
        self.vehicle_log: list[tuple] | None = [] if record_trajectory else None
        self._pending: _Pending | None = None  # set by observe(), consumed by advance()
        self._last_step: tuple | None = None  # (fleet, egos, driver codes) of the last step(): what snapshot() reads

    # ------------------------------------------------------------------ time
    @property
    def batch(self) -> int:
        return self.densities.size

    @property
    def time(self) -> float:
        return self.step_index * self.world_params.dt

    # ------------------------------------------------------------------ one step
    def step(self, mode: str = "rule", model: Model | None = None, want_experience: bool = False,
             model_share: float = 1.0) -> StepExperience | None:
        """One step of every intersection; mode ``dagger`` lets the model drive `model_share` of the vehicles."""
        if mode not in MODES:
            raise ValueError(f"unknown driving mode {mode!r}; expected one of {', '.join(MODES)}")
        if mode != "rule" and model is None:
            raise ValueError(f"mode {mode!r} needs a model")
        needs_state = want_experience or mode != "rule"
        seen = self.observe(want_state=needs_state)
        n = seen.vehicle_id.size
        if n == 0:
            self._last_step = None
            self._advance(np.zeros(0))
            return None
        a_model = None
        if needs_state and model is not None:
            a_model = np.asarray(model(seen.state), dtype=float).reshape(-1)
        seen.model_action = a_model
        if mode != "rule" and a_model is None:
            a_model = np.zeros(n)
        action = mix_actions(mode, seen.rule_action, a_model, self.config.learning.mix_epsilon)
        p = self._pending
        drivers = np.full(n, DRIVER_RULE if mode == "rule" else DRIVER_MODEL, dtype=np.uint8)
        if mode == "dagger":
            action = self._dagger(p.fleet, p.egos, p.now, a_model, seen.rule_action, model_share, drivers)
        self._last_step = (p.fleet, p.egos, drivers)
        self._advance(action)
        return seen if want_experience else None

    def observe(self, want_state: bool = True) -> StepExperience:
        """The first half of a step: arrivals join the queues, ready vehicles enter, and every controlled
        vehicle's state (`want_state`) and rule action are computed, rows in `np.nonzero(fleet.active)`
        order. Exactly one `advance` must follow before the next `observe` or `step`."""
        if self._pending is not None:
            raise RuntimeError("observe() again before advance(): every observation is acted on exactly once")
        now = self.time
        self._admit_arrivals(now)
        if self.engine == "compiled":
            state, a_rule = self._observe_compiled(now, want_state)
        else:
            state, a_rule = self._observe_numpy(now, want_state)
        p = self._pending
        return StepExperience(p.egos[0], p.fleet.vehicle_id[p.egos], state, a_rule, None, now, p.egos[1])

    def advance(self, action: np.ndarray) -> StepOutcome:
        """The second half of a step: every row of the last observation executes its acceleration (one
        per row, clipped to [a_min, a_max] like any mode's), then collisions and exits. The outcome is
        read from the fleet right after the step, before the next entries can reuse an exited slot."""
        p = self._pending
        if p is None:
            raise RuntimeError("advance() needs an observe() first")
        action = np.asarray(action, dtype=float).reshape(-1)
        if action.size != p.egos[0].size:
            raise ValueError(f"advance needs one action per observed vehicle ({p.egos[0].size}), got {action.size}")
        f, at = p.fleet, p.egos
        was_collided, was_accelerating = f.collided[at], f.acceleration[at]  # fancy indexing copies
        self._advance(action)
        collided, acceleration = f.collided[at], f.acceleration[at]
        return StepOutcome(at, f.position[at], f.velocity[at], acceleration, f.last_action[at],
                           (acceleration - was_accelerating) / self.world_params.dt, collided, collided & ~was_collided, ~f.active[at])

    def _advance(self, action: np.ndarray) -> None:
        p, self._pending = self._pending, None
        if p is None:
            raise RuntimeError("advance() needs an observe() first")
        if self.engine == "compiled":
            self._advance_compiled(p, action)
            return
        if p.k:
            self._move(p.fleet, action)
        self.step_index += 1
        if p.k:
            self._collide_and_exit(p.fleet, self.time)

    def run(self, seconds: float, mode: str = "rule", model: Model | None = None) -> list[dict]:
        for _ in range(int(round(seconds / self.world_params.dt))):
            self.step(mode, model)
        return self.metrics()

    def metrics(self) -> list[dict]:
        return summarize(self.tally, self.queue_count.sum(axis=1))

    # ------------------------------------------------------------------ parts of a step
    def _admit_arrivals(self, now: float) -> None:
        bs, ls, ts = self.arrivals.due(now)
        if bs.size == 0:
            return
        order = np.lexsort((ts, bs))  # per intersection in time order, so ids follow arrival order
        bs, ls, ts = bs[order], ls[order], ts[order]
        first = np.searchsorted(bs, bs)  # index of each intersection's first arrival in this batch
        ids = self.next_id[bs] + (np.arange(bs.size) - first)
        np.add.at(self.next_id, bs, 1)
        for j in range(bs.size):  # queue insertion is ordered per lane; arrivals are a handful a step
            self._enqueue(bs[j], ls[j], ts[j], ids[j])

    def _enqueue(self, b: int, lane: int, t: float, vid: int) -> None:
        if self.queue_count[b, lane] == self.queue_time.shape[2]:
            self._grow_queue()
        q = self.queue_time.shape[2]
        slot = (self.queue_head[b, lane] + self.queue_count[b, lane]) % q
        self.queue_time[b, lane, slot] = t
        self.queue_id[b, lane, slot] = vid
        self.queue_count[b, lane] += 1
        self.queued += 1

    def _grow_queue(self) -> None:
        """Double the entry-queue rings, unrolled so that every head is at 0."""
        q = self.queue_time.shape[2]
        order = (self.queue_head[..., None] + np.arange(q)) % q
        for name in ("queue_time", "queue_id"):
            unrolled = np.take_along_axis(getattr(self, name), order, axis=2)
            setattr(self, name, np.concatenate([unrolled, np.zeros_like(unrolled)], axis=2))
        self.queue_head[:] = 0

    def _enter_vehicles(self, now: float) -> None:
        w = self.world_params
        waiting = self.queue_count > 0
        if not waiting.any():
            return
        last = np.where(self.fleet.active, self.fleet.position, -np.inf).max(axis=2)
        ready = waiting & (last <= w.lane_length - w.entry_gap)  # (B, 4); a lane's entry only sees its own lane
        for group in NON_CROSSING_GROUPS:  # in order: the second group sees the first group's bookings
            bs, which = np.nonzero(ready[:, group])
            if bs.size:
                self._admit(bs, np.asarray(group)[which], now)

    def _admit(self, bs: np.ndarray, lanes: np.ndarray, now: float) -> None:
        """Move the queue heads of (bs[i], lanes[i]) into free slots (lanes of one call never cross)."""
        w, fleet = self.world_params, self.fleet
        plan = np.full(bs.size, np.nan)
        if self.rule.variant == "default":
            plan, feasible = plan_slots(fleet, bs, lanes, now, w, self.rule)
            bs, lanes, plan = bs[feasible], lanes[feasible], plan[feasible]
            if bs.size == 0:
                return
        free = ~fleet.active[bs, lanes]
        if not free.any(axis=1).all():
            self.fleet = fleet = fleet.grown(2 * fleet.capacity)
            free = ~fleet.active[bs, lanes]
        slot = np.argmax(free, axis=1)
        head = self.queue_head[bs, lanes]
        for name, value in (
            ("active", True),
            ("position", w.lane_length),
            ("velocity", w.v_init),
            ("acceleration", 0.0),
            ("last_action", 0.0),
            ("vehicle_id", self.queue_id[bs, lanes, head]),
            ("arrival_time", self.queue_time[bs, lanes, head]),
            ("entry_time", now),
            ("steps", 0),
            ("jerk_sq_sum", 0.0),
            ("collided", False),
            ("plan_time", plan),
        ):
            getattr(fleet, name)[bs, lanes, slot] = value
        self.queue_head[bs, lanes] = (head + 1) % self.queue_time.shape[2]
        self.queue_count[bs, lanes] -= 1
        self.queued -= bs.size
        count_entries(self.tally, np.bincount(bs, minlength=self.batch))

    def _observe_numpy(self, now: float, want_state: bool) -> tuple[np.ndarray | None, np.ndarray]:
        """observe() on the numpy reference: entry, then the cyber lane that the rule and the state share."""
        w, r = self.world_params, self.rule
        self._enter_vehicles(now)
        k = self.fleet.used_slots()
        fleet = self.fleet.view(k)
        egos = np.nonzero(fleet.active)
        self._pending = _Pending(now, k, egos, fleet)
        if not k:
            return (np.zeros((0, STATE_DIM), dtype=np.float32) if want_state else None), np.zeros(0)
        view = cyber_lane(fleet, w.conflict_offset, r.arrival_time_filter)
        a_rule = rule_action(fleet, now, w, r, view)[egos]
        flat_state = None
        if want_state:
            flat_state = cyber_lane_state(fleet, w.conflict_offset, self.config.state.n_neighbors, self.config.state.pad_gap, view=view)
            self._add_reservation(flat_state, fleet, view.egos, now)
        return flat_state, a_rule

    def _move(self, fleet: Fleet, executed: np.ndarray) -> None:
        """Eq. 1 and the jerk tally for the active slots of `fleet`, under one action per active slot."""
        w, active = self.world_params, fleet.active
        action = np.zeros(active.shape)
        action[active] = executed
        position, velocity, acceleration, command = kinematics(fleet.position, fleet.velocity, action, w)
        jerk = jerk_squared(acceleration, fleet.acceleration, w.dt)
        for name, value in (
            ("position", position),
            ("velocity", velocity),
            ("acceleration", acceleration),
            ("last_action", command),
        ):
            np.copyto(getattr(fleet, name), value, where=active)
        fleet.jerk_sq_sum += np.where(active, jerk, 0.0)
        fleet.steps += active
        self.vehicle_steps += int(active.sum())

    def _dagger(self, fleet: Fleet, egos, now: float, a_model: np.ndarray, a_rule: np.ndarray, share: float,
                drivers: np.ndarray | None = None) -> np.ndarray:
        """Mode dagger's action per ego: the model's for its share of vehicles, unless the shield takes over
        (``drivers``, when given, is set to who chose each ego's action: rule, model or the fallback)."""
        self.shield_stats[1] += a_model.size
        driven = model_driven(fleet.vehicle_id[egos], share)
        breaks = None
        if self.config.learning.shield:
            lead_gap, lead_v = own_lane_leader(fleet, egos)
            breaks = shield_breaks(a_model, a_rule, fleet.position[egos], fleet.velocity[egos], fleet.plan_time[egos], now,
                                   lead_gap, lead_v, self.world_params, self.rule)
            self.shield_stats[2] += int((driven & breaks).sum())
        self.shield_stats[0] += int(driven.sum())
        if drivers is not None:
            drivers[:] = np.where(driven, DRIVER_MODEL, DRIVER_RULE)
            if breaks is not None:
                drivers[driven & breaks] = DRIVER_FALLBACK
        return dagger_actions(a_model, a_rule, driven, breaks)

    def snapshot(self, b: int = 0) -> dict[str, np.ndarray]:
        """Intersection ``b``'s vehicles still controlled after the last `step`: id, lane, position, velocity,
        collided and who drove them in that step (``DRIVER_*``) — what a viewer draws. Empty before any step."""
        empty = {"vehicle_id": np.zeros(0, np.int64), "lane": np.zeros(0, np.int64), "position": np.zeros(0),
                 "velocity": np.zeros(0), "collided": np.zeros(0, bool), "driver": np.zeros(0, np.uint8)}
        if self._last_step is None:
            return empty
        fleet, (bs, lanes, slots), drivers = self._last_step
        keep = (bs == b) & fleet.active[bs, lanes, slots]
        at = (bs[keep], lanes[keep], slots[keep])
        return {"vehicle_id": fleet.vehicle_id[at], "lane": lanes[keep], "position": fleet.position[at],
                "velocity": fleet.velocity[at], "collided": fleet.collided[at], "driver": drivers[keep]}

    def _add_reservation(self, state: np.ndarray, fleet: Fleet, egos, now: float) -> None:
        """With ``state.features = "reservation"`` the last neighbour's block carries the ego's slot instead."""
        if self.config.state.features == "reservation" and state.shape[0]:
            b, lane, slot = egos
            state[:, -FEATURES_PER_VEHICLE:] = reservation_features(
                fleet.plan_time[b, lane, slot], fleet.position[b, lane, slot], now, self.world_params.conflict_offset, self.world_params.v_max)

    def _collide_and_exit(self, fleet: Fleet, now: float) -> None:
        w = self.world_params
        hit = self._collisions(fleet)
        count_new_collisions(self.tally, hit & ~fleet.collided)
        fleet.collided |= hit
        if self.trajectory is not None:
            self._record_rows(fleet, now, fleet.active)
        exiting = fleet.active & (fleet.position < w.exit_position)
        if exiting.any():
            count_exits(self.tally, exiting, now - fleet.arrival_time, fleet.jerk_sq_sum, fleet.steps, w.road_length)
            if self.vehicle_log is not None:
                self.vehicle_log += self._vehicle_rows(fleet, exiting, now)
            fleet.active &= ~exiting
            fleet.plan_time[exiting] = np.nan

    def _collisions(self, fleet: Fleet) -> np.ndarray:
        """(B, 4, K) bool: who is in a collision after the step (the SUMO backend asks SUMO instead)."""
        return colliding(fleet, self.world_params)

    # ------------------------------------------------------------------ the compiled engine
    def _observe_compiled(self, now: float, want_state: bool) -> tuple[np.ndarray | None, np.ndarray]:
        """observe() through `kernels`: entry, then each ego's state and rule action in one pass."""
        if self.queued:
            self._enter_compiled(now)
        f, paper = self.fleet, self.rule.variant == "paper"
        k, egos, state, a_rule, front_back = self.kernels.observe(
            f.active, f.position, f.velocity, f.acceleration, f.last_action, f.plan_time,
            now, self.params, self.config.state.n_neighbors, want_state, paper,
        )  # fmt: skip
        at = (egos[0], egos[1], egos[2])
        self._pending = _Pending(now, k, at, f, egos)
        if k and want_state:
            self._add_reservation(state, f, at, now)
        if k and paper:
            a_rule = self._paper_action(egos, front_back)
        return (state if want_state else None), a_rule

    def _advance_compiled(self, p: _Pending, action: np.ndarray) -> None:
        """The same update as _move and _collide_and_exit, through `kernels.advance`."""
        self.step_index += 1
        if not p.k:
            return
        f, t, later = p.fleet, self.tally, self.time
        action = np.ascontiguousarray(action, dtype=float)
        self.kernels.advance(
            f.active, f.position, f.velocity, f.acceleration, f.last_action, f.steps, f.jerk_sq_sum, f.collided,
            f.arrival_time, f.plan_time, p.raw_egos, action, p.k, later, self.params,
            t.collided, t.completed, t.velocity_sum, t.jerk_sum_sum, t.jerk_per_step_sum, self.exited,
        )  # fmt: skip
        self.vehicle_steps += p.raw_egos.shape[1]
        if self.trajectory is not None:
            self._record_rows(f, later, f.active | self.exited)
            if self.exited.any():
                self.vehicle_log += self._vehicle_rows(f, self.exited, later)

    def _enter_compiled(self, now: float) -> None:
        while True:
            f, reserve = self.fleet, self.rule.variant == "default"
            admitted = self.kernels.admit(
                f.active, f.position, f.velocity, f.acceleration, f.last_action, f.vehicle_id, f.arrival_time,
                f.entry_time, f.steps, f.jerk_sq_sum, f.collided, f.plan_time,
                self.queue_time, self.queue_id, self.queue_head, self.queue_count, self.tally.vehicles, now, self.params, reserve,
            )  # fmt: skip
            if admitted >= 0:
                self.queued -= admitted
                return
            self.fleet = f.grown(2 * f.capacity)  # a ready lane is full
            self.exited = np.zeros(self.fleet.active.shape, dtype=bool)

    def _paper_action(self, egos: np.ndarray, fb: np.ndarray) -> np.ndarray:
        """The paper rule's Eqs. 8–12 in numpy (rule.paper_action) from the kernel's neighbours."""
        f, at = self.fleet, (egos[0], egos[1], egos[2])
        near = FrontBack(fb[:, 0], fb[:, 1], fb[:, 2], fb[:, 3], fb[:, 4])
        return paper_action(near, fb[:, 5], fb[:, 6], f.velocity[at], f.position[at], self.world_params, self.rule)

    # ------------------------------------------------------------------ trajectory export support
    def _record_rows(self, fleet: Fleet, now: float, mask: np.ndarray) -> None:
        """One trajectory row per vehicle in `mask` (the vehicles controlled in the step just taken)."""
        b, lane, _ = np.nonzero(mask)
        x, y = vehicle_xy(fleet, self.world_params)
        fields = (fleet.vehicle_id, lane, fleet.position, x, y, fleet.velocity, fleet.acceleration)
        rows = np.column_stack([np.full(b.size, now), b, *(f if f is lane else f[mask] for f in fields)])
        self.trajectory.append(rows)

    @staticmethod
    def _vehicle_rows(fleet: Fleet, mask: np.ndarray, exit_time: float | None) -> list[tuple]:
        b, lane, _ = np.nonzero(mask)
        fields = (fleet.vehicle_id[mask], fleet.arrival_time[mask], fleet.entry_time[mask], fleet.collided[mask])
        return [(int(bi), int(v), int(li), float(ta), float(te), bool(c), exit_time) for bi, li, v, ta, te, c in zip(b, lane, *fields)]

    def vehicle_records(self) -> list[tuple]:
        """(intersection, vehicle_id, lane, arrival, entry, collided, exit or None) of every vehicle that
        entered: those that exited, then those still controlled."""
        return self.vehicle_log + self._vehicle_rows(self.fleet, self.fleet.active, None)
