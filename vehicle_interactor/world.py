"""A batch of intersections stepped together: arrivals, entry, state, action, Eq. 1, collisions, exits.

`World.step` reads top to bottom as one step of the simulation. Everything heavy is a pure function
over (intersection, lane, slot) arrays from this package (`cyber_lane`, `rule`, `physics`, `metrics`);
the World only keeps the state. Two engines step it: ``numpy`` calls those functions (the reference,
easy to read), ``compiled`` (the default) calls their compiled equivalents in `kernels`, which give
the same results bit for bit in a fraction of the time (tests/unit/test_kernels.py).
"""

from __future__ import annotations

from collections.abc import Callable, Sequence
from dataclasses import dataclass

import numpy as np

from common.config import DUCFConfig
from vehicle_interactor.arrivals import ArrivalProcess
from vehicle_interactor.cyber_lane import FEATURES_PER_VEHICLE, FrontBack, cyber_lane, cyber_lane_state, reservation_features
from vehicle_interactor.fleet import Fleet
from vehicle_interactor.geometry import N_LANES
from vehicle_interactor.metrics import Tally, count_entries, count_exits, count_new_collisions, jerk_squared, summarize
from vehicle_interactor.physics import colliding, kinematics, vehicle_xy
from vehicle_interactor.rule import (MODES, dagger_actions, mix_actions, model_driven, own_lane_leader, paper_action,
                                     plan_slots, rule_action, shield_breaks)

Model = Callable[[np.ndarray], np.ndarray]  # states (n, 24) → accelerations (n,)
NON_CROSSING_GROUPS = ((0, 1), (2, 3))  # opposite lanes: their entries never constrain each other
ENGINES = ("compiled", "numpy")


@dataclass
class StepExperience:
    """What each controlled vehicle saw and did in one step (flat over vehicles)."""

    intersection: np.ndarray  # (n,) int
    vehicle_id: np.ndarray  # (n,) int64
    state: np.ndarray  # (n, 24) float32
    rule_action: np.ndarray  # (n,)
    model_action: np.ndarray | None  # (n,) or None when no model ran
    time: float


class World:
    """Intersections b = 0…B−1 at `densities[b]` veh/lane/hour; intersection b draws from seed (seed, b),
    or from (seeds[b], 0) when `seed` is a sequence, so one batch reproduces the same runs one by one.
    `engine` picks the compiled kernels (default) or the numpy reference; both give the same runs."""

    def __init__(
        self,
        config: DUCFConfig,
        densities: Sequence[float],
        seed: int | Sequence[int] = 0,
        capacity: int = 16,
        record_trajectory: bool = False,
        engine: str = "compiled",
    ):
        if engine not in ENGINES:
            raise ValueError(f"unknown engine {engine!r}; expected one of {', '.join(ENGINES)}")
        densities = np.asarray(densities, dtype=float)
        if densities.ndim != 1 or densities.size == 0:
            raise ValueError("densities must be a non-empty list")
        if (densities < 0).any() or not np.isfinite(densities).all():
            raise ValueError(f"densities must be finite and ≥ 0 veh/lane/hour, got {densities.tolist()}")
        self.config = config
        self.world, self.rule = config.world, config.rule
        self.densities = densities
        b = densities.size
        seeds = [[int(seed), i] for i in range(b)] if np.isscalar(seed) else [[int(s), 0] for s in seed]
        if len(seeds) != b:
            raise ValueError("one seed per intersection is needed")
        self.arrivals = ArrivalProcess(
            densities, [np.random.default_rng(np.random.SeedSequence(s)) for s in seeds], self.world.headway_floor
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

    # ------------------------------------------------------------------ time
    @property
    def batch(self) -> int:
        return self.densities.size

    @property
    def time(self) -> float:
        return self.step_index * self.world.dt

    # ------------------------------------------------------------------ one step
    def step(self, mode: str = "rule", model: Model | None = None, want_experience: bool = False,
             model_share: float = 1.0) -> StepExperience | None:
        """One step of every intersection; mode ``dagger`` lets the model drive `model_share` of the vehicles."""
        if mode not in MODES:
            raise ValueError(f"unknown driving mode {mode!r}; expected one of {', '.join(MODES)}")
        if mode != "rule" and model is None:
            raise ValueError(f"mode {mode!r} needs a model")
        now = self.time
        self._admit_arrivals(now)
        if self.engine == "compiled":
            return self._step_compiled(now, mode, model, want_experience, model_share)
        self._enter_vehicles(now)
        k = self.fleet.used_slots()
        experience = None
        fleet = self.fleet.view(k)
        if k:
            experience = self._act(fleet, now, mode, model, want_experience, model_share)
        self.step_index += 1
        if k:
            self._collide_and_exit(fleet, self.time)
        return experience

    def run(self, seconds: float, mode: str = "rule", model: Model | None = None) -> list[dict]:
        for _ in range(int(round(seconds / self.world.dt))):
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
        w = self.world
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
        w, fleet = self.world, self.fleet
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

    def _act(self, fleet: Fleet, now: float, mode: str, model: Model | None, want_experience: bool,
             model_share: float) -> StepExperience | None:
        w, r = self.world, self.rule
        needs_state = want_experience or mode != "rule"
        view = cyber_lane(fleet, w.conflict_offset, r.arrival_time_filter)  # the rule and the state both read it
        a_rule = rule_action(fleet, now, w, r, view)
        active = fleet.active
        a_model = None
        experience = None
        if needs_state:
            flat_state = cyber_lane_state(fleet, w.conflict_offset, self.config.state.n_neighbors, self.config.state.pad_gap, view=view)
            self._add_reservation(flat_state, fleet, view.egos, now)
            if model is not None and flat_state.shape[0]:
                a_model = np.zeros(active.shape)
                a_model[active] = np.asarray(model(flat_state), dtype=float).reshape(-1)
            if want_experience:
                experience = StepExperience(
                    intersection=np.nonzero(active)[0],
                    vehicle_id=fleet.vehicle_id[active],
                    state=flat_state,
                    rule_action=a_rule[active],
                    model_action=None if a_model is None else a_model[active],
                    time=now,
                )
        if mode != "rule" and a_model is None:
            a_model = np.zeros(active.shape)
        action = mix_actions(mode, a_rule, a_model, self.config.learning.mix_epsilon)
        if mode == "dagger":
            action = action.copy()
            action[active] = self._dagger(fleet, np.nonzero(active), now, a_model[active], a_rule[active], model_share)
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
        return experience

    def _dagger(self, fleet: Fleet, egos, now: float, a_model: np.ndarray, a_rule: np.ndarray, share: float) -> np.ndarray:
        """Mode dagger's action per ego: the model's for its share of vehicles, unless the shield takes over."""
        self.shield_stats[1] += a_model.size
        driven = model_driven(fleet.vehicle_id[egos], share)
        breaks = None
        if self.config.learning.shield:
            lead_gap, lead_v = own_lane_leader(fleet, egos)
            breaks = shield_breaks(a_model, a_rule, fleet.position[egos], fleet.velocity[egos], fleet.plan_time[egos], now,
                                   lead_gap, lead_v, self.world, self.rule)
            self.shield_stats[2] += int((driven & breaks).sum())
        self.shield_stats[0] += int(driven.sum())
        return dagger_actions(a_model, a_rule, driven, breaks)

    def _add_reservation(self, state: np.ndarray, fleet: Fleet, egos, now: float) -> None:
        """With ``state.features = "reservation"`` the last neighbour's block carries the ego's slot instead."""
        if self.config.state.features == "reservation" and state.shape[0]:
            b, lane, slot = egos
            state[:, -FEATURES_PER_VEHICLE:] = reservation_features(
                fleet.plan_time[b, lane, slot], fleet.position[b, lane, slot], now, self.world.conflict_offset, self.world.v_max)

    def _collide_and_exit(self, fleet: Fleet, now: float) -> None:
        w = self.world
        hit = colliding(fleet, w)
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

    # ------------------------------------------------------------------ the compiled engine
    def _step_compiled(self, now: float, mode: str, model: Model | None, want_experience: bool,
                       model_share: float) -> StepExperience | None:
        """The same step as above through `kernels`: entry, then observe (state, rule), the model, advance."""
        if self.queued:
            self._enter_compiled(now)
        f, needs_state, paper = self.fleet, want_experience or mode != "rule", self.rule.variant == "paper"
        k, egos, state, a_rule, front_back = self.kernels.observe(
            f.active, f.position, f.velocity, f.acceleration, f.last_action, f.plan_time,
            now, self.params, self.config.state.n_neighbors, needs_state, paper,
        )  # fmt: skip
        self.step_index += 1
        if not k:
            return None
        if needs_state:
            self._add_reservation(state, f, egos, now)
        if paper:
            a_rule = self._paper_action(egos, front_back)
        a_model = None
        if needs_state and model is not None:
            a_model = np.asarray(model(state), dtype=float).reshape(-1)
        experience = None
        if want_experience:
            vehicle_id = f.vehicle_id[egos[0], egos[1], egos[2]]
            experience = StepExperience(egos[0], vehicle_id, state, a_rule, a_model, now)
        if mode != "rule" and a_model is None:
            a_model = np.zeros(a_rule.shape)
        action = mix_actions(mode, a_rule, a_model, self.config.learning.mix_epsilon)
        if mode == "dagger":
            action = self._dagger(f, (egos[0], egos[1], egos[2]), now, a_model, a_rule, model_share)
        action = np.ascontiguousarray(action, dtype=float)
        t, later = self.tally, self.time
        self.kernels.advance(
            f.active, f.position, f.velocity, f.acceleration, f.last_action, f.steps, f.jerk_sq_sum, f.collided,
            f.arrival_time, f.plan_time, egos, action, k, later, self.params,
            t.collided, t.completed, t.velocity_sum, t.jerk_sum_sum, t.jerk_per_step_sum, self.exited,
        )  # fmt: skip
        self.vehicle_steps += egos.shape[1]
        if self.trajectory is not None:
            self._record_rows(f, later, f.active | self.exited)
            if self.exited.any():
                self.vehicle_log += self._vehicle_rows(f, self.exited, later)
        return experience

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
        return paper_action(near, fb[:, 5], fb[:, 6], f.velocity[at], f.position[at], self.world, self.rule)

    # ------------------------------------------------------------------ trajectory export support
    def _record_rows(self, fleet: Fleet, now: float, mask: np.ndarray) -> None:
        """One trajectory row per vehicle in `mask` (the vehicles controlled in the step just taken)."""
        b, lane, _ = np.nonzero(mask)
        x, y = vehicle_xy(fleet, self.world)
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
