"""The vehicle interactor daemon: one intersection's world, every vehicle an interactor on the wire.

Each step every controlled vehicle produces an experience (s, a_rule). With a model it also computes
the loss (π(s) − a_rule)² and uploads the experience under its own key only when the loss exceeds the
trainer's threshold Th (loss-aware selection, paper Section IV); with no model or no Th yet, it uploads
everything. It fetches the newest model and Th at start (get on the trainer's queryable), then follows
their updates. To keep gradient steps per simulated second fixed, it does not run more than
``learning.max_lead_s`` simulated seconds ahead of what its trainer has trained on.

A restarted interactor resumes its clock at the simulated time its trainer says it has trained on
(the first threshold it receives), under a new ``run_id`` that tells the trainer the clock restarted;
episode numbers follow from the clock. Models and thresholds are refused, and counted per reason, when
they fail :mod:`common.validation` or claim training on time this interactor has not yet simulated.

This module is the adapter (docs/ARCHITECTURE.md, "Protocol cores — vehicle interactor"): which model
the vehicles drive is decided by :mod:`vehicle_interactor.lineage`, whether the world may step and what
the clock and Th are by :mod:`vehicle_interactor.pacing`; both are pure and tested alone. Here are the
bus, the world, decoding and validation, the lock, logging and counting.
"""

from __future__ import annotations

import logging
import secrets
import threading
import time
from collections import OrderedDict, deque
from dataclasses import dataclass, field

import numpy as np

from common import keys
from common.bus import Bus, Handle, get_latest
from common.codec import RejectCounter, encode
from common.config import DUCFConfig
from common.messages import (EXPERIENCE_RECORD, SNAPSHOT_MAX_VEHICLES, SNAPSHOT_VEHICLE, STATE_DIM, Clock, EdgeMetrics, EdgeModel,
                             ExperienceBatch, GlobalModel, Snapshot, Threshold, experience_records)
from common.model_file import global_version_of, load_checked
from common.policy import NumpyPolicy, expected_shapes
from common.runtime import StopFlag, event
from common.signing import Signer
from common.validation import Bounds, decode_model, edge_model_problem, global_model_problem, threshold_problem
from common.wire_limits import limits_from_config
from vehicle_interactor.lineage import Decision, ModelLineage
from vehicle_interactor.pacing import TrainerPacing
from vehicle_interactor.selection import LastUploads, adaptive_keep, novelty, select_for_upload
from vehicle_interactor.world import World

log = logging.getLogger("ducf.vehicle")
KEEP_RECORDS = 1000  # episode records kept for the stats file; older ones are in the log
CLOCK_EVERY_STEPS = 5  # publish the simulated clock twice a simulated second


@dataclass
class UploadCounters:
    """Experiences generated / uploaded and bytes sent: totals, and per vehicle for the newest vehicles.

    The per-vehicle table keeps at most ``max_vehicles`` entries (the oldest vehicle is dropped first):
    a long-running interactor meets unboundedly many vehicles, the totals stay exact.
    """

    max_vehicles: int = 10_000
    total: dict = field(default_factory=lambda: {"generated": 0, "uploaded": 0, "bytes_sent": 0})
    vehicles: OrderedDict = field(default_factory=OrderedDict)

    def add(self, vid: str, generated: int = 0, uploaded: int = 0, bytes_sent: int = 0) -> None:
        row = self.vehicles.get(vid)
        if row is None:
            row = self.vehicles[vid] = {"generated": 0, "uploaded": 0, "bytes_sent": 0}
            if len(self.vehicles) > self.max_vehicles:
                self.vehicles.popitem(last=False)
        for key, n in (("generated", generated), ("uploaded", uploaded), ("bytes_sent", bytes_sent)):
            row[key] += n
            self.total[key] += n

    def totals(self) -> dict[str, int]:
        gen, up = self.total["generated"], self.total["uploaded"]
        return {"generated": gen, "uploaded": up, "discarded": gen - up, "bytes_sent": self.total["bytes_sent"]}

    def per_vehicle(self) -> dict[str, dict[str, int]]:
        return {v: {**r, "discarded": r["generated"] - r["uploaded"]} for v, r in self.vehicles.items()}


def _core_field(core: str, name: str, doc: str, *, settable: bool = False) -> property:
    """An attribute of the interactor that is one of its core's (stats, tests and benchmarks read it)."""
    def get(self):
        return getattr(getattr(self, core), name)

    def put(self, value) -> None:
        setattr(getattr(self, core), name, value)
    return property(get, put if settable else None, doc=doc)


class VehicleInteractor:
    """The adapter: wires the world, the bus and the two protocol cores together.

    Which model the vehicles drive is :class:`~vehicle_interactor.lineage.ModelLineage`'s; the clock, the
    threshold and whether the world may step are :class:`~vehicle_interactor.pacing.TrainerPacing`'s.
    The callbacks decode and validate (common.validation), offer the message to a core under the lock,
    count its refusal or log its take, and return the core's decision (None when refused before it).
    """

    policy = _core_field("lineage", "policy", "the model the vehicles drive (None: the rule)")
    model_version = _core_field("lineage", "model_version", "of the newest edge model taken (0: none yet)")
    global_version = _core_field("lineage", "global_version", "the global model driven, or the one the edge model descends from")
    model_source = _core_field("lineage", "source", '"edge", "global" or "file": where the model driven came from')
    trainer_alive = _core_field("lineage", "trainer_alive", "whether the trainer's liveliness token is up")
    threshold = _core_field("pacing", "threshold", "the trainer's newest Th (None: upload everything)")
    trained_sim_time = _core_field("pacing", "trained_sim_time", "simulated time the trainer says it has trained on")
    trainer_seen = _core_field("pacing", "trainer_seen", "a threshold has been taken")
    resumed = _core_field("pacing", "resumed", "the clock has been set from the trainer's first threshold")
    sim_clock = _core_field("pacing", "sim_clock", "simulated seconds over all episodes (benchmarks set it)", settable=True)

    def __init__(self, cfg: DUCFConfig, bus: Bus, intersection: str, density: float, stop: StopFlag):
        self.cfg, self.bus, self.intersection, self.density, self.stop = cfg, bus, keys.check_id(intersection), density, stop
        self.rejects = RejectCounter(log, limits_from_config(cfg))
        self.signer = Signer.from_config(cfg)  # verifies only: a vehicle signs nothing
        self.bounds = Bounds.from_config(cfg)
        self.shapes = expected_shapes(cfg.learning.hidden)
        self.run_id = secrets.token_hex(8)  # new each start: tells the trainer our clock restarted
        self.counters = UploadCounters(cfg.limits.max_tracked_vehicles)
        self.lineage = ModelLineage(cfg.limits.max_version_step)
        self.pacing = TrainerPacing(cfg.learning.max_lead_s, cfg.limits.clock_slack_s, learn=cfg.vehicle.learn)
        self.shield_totals = [0, 0, 0]  # mode dagger: model-driven vehicle steps, vehicle steps, shield take-overs
        self.last_uploads = LastUploads(STATE_DIM)  # adaptive selection: what each vehicle of the episode last sent
        self.step_count = 0
        self.episodes_done: deque[dict] = deque(maxlen=KEEP_RECORDS)  # the newest episodes' metrics (stats)
        self.snapshot_publisher = None  # declared in run(): its matching status says whether anyone watches
        self.snapshots_sent = 0
        self._next_snapshot = 0.0
        self._lock = threading.Lock()  # the cores are touched by the bus's callbacks and the world's loop
        if cfg.vehicle.model_file:
            self.load_model_file(cfg.vehicle.model_file)

    def load_model_file(self, path: str) -> None:
        """Start from a model file; ValueError (exit 2) when it is unreadable, invalid or for another state layout."""
        msg, arrays = load_checked(path, self.bounds, self.cfg.learning.hidden)
        with self._lock:
            self.lineage.start_from_file(global_version_of(msg), NumpyPolicy(arrays, self.cfg.learning.hidden))
        event(log, "model_loaded", path=str(path), global_version=self.global_version)

    # ------------------------------------------------------------------ inputs from the trainer and the cloud
    def on_model(self, payload) -> Decision | None:
        got = decode_model(self.rejects, payload, EdgeModel, "edge_model", self.shapes,
                           lambda m, a: "wrong_intersection" if m.intersection != self.intersection
                           else self.signer.problem(m) or edge_model_problem(self.bounds, m, a))
        if got is None:
            return None
        msg, arrays = got
        policy = NumpyPolicy(arrays, hidden=self.cfg.learning.hidden)
        with self._lock:
            have = self.lineage.model_version
            decision = self.lineage.offer_edge(msg.version, msg.global_version, policy)
        if decision.refused:
            self.rejects.refuse("edge_model", decision.reason, f"version={msg.version} have={have}")
        elif decision.taken:
            event(log, "model_received", version=msg.version, global_version=msg.global_version)
        return decision

    def on_global(self, payload) -> Decision | None:
        """The cloud's global model: driven only while no trainer of ours is alive (a deployment, or a trainer
        down); with a trainer up, the trainer adopts it and passes it on as its edge model (not even decoded)."""
        if not self.lineage.takes_globals:
            return None
        got = decode_model(self.rejects, payload, GlobalModel, "global_model", self.shapes,
                           lambda m, a: self.signer.problem(m) or global_model_problem(self.bounds, m, a))
        if got is None:
            return None
        msg, arrays = got
        policy = NumpyPolicy(arrays, hidden=self.cfg.learning.hidden)
        with self._lock:
            have = self.lineage.global_version
            decision = self.lineage.offer_global(msg.version, policy)
        if decision.refused:
            self.rejects.refuse("global_model", decision.reason, f"version={msg.version} have={have}")
        elif decision.taken:
            event(log, "global_model_received", round=msg.round, global_version=msg.version)
        return decision

    def on_trainer_alive(self, key: str, up: bool) -> None:
        with self._lock:
            self.lineage.trainer_up(up)

    def look_up_global(self) -> None:
        """With no trainer alive, ask the aggregator for its newest global model (at most every 2 s)."""
        now = time.monotonic()
        with self._lock:
            if not self.lineage.global_lookup_due(now):
                return
        payload = get_latest(self.bus, keys.cloud_model(), timeout_s=0.5)
        with self._lock:
            self.lineage.global_looked_up(now, answered=payload is not None)
        if payload is not None:
            self.on_global(payload)

    def on_threshold(self, payload) -> Decision | None:
        msg = self.rejects.decode(payload, Threshold, "threshold")
        if msg is None:
            return None
        problem = "wrong_intersection" if msg.intersection != self.intersection else threshold_problem(self.bounds, msg)
        if problem is not None:
            self.rejects.refuse("threshold", problem, f"trained_sim_time={msg.trained_sim_time:.6g}")
            return None
        with self._lock:
            decision = self.pacing.offer_threshold(msg.threshold, msg.trained_sim_time)
        if decision.refused:
            self.rejects.refuse("threshold", decision.reason, f"trained_sim_time={msg.trained_sim_time:.6g}")
        return decision

    # ------------------------------------------------------------------ the loop
    def declare(self) -> list[Handle]:
        """Everything the vehicle interactor declares on its bus, its liveliness token last (undeclare in reverse)."""
        s, x = self.bus, self.intersection
        # not reliable, unlike every other put: a picture for a viewer is better lost than slowing the world down
        self.snapshot_publisher = s.publisher(keys.snapshot(x), reliable=False)
        return [
            self.snapshot_publisher,
            s.subscribe(keys.edge_model(x), lambda m: self.on_model(m.payload)),
            s.subscribe(keys.edge_threshold(x), lambda m: self.on_threshold(m.payload)),
            s.subscribe(keys.cloud_model(), lambda m: self.on_global(m.payload)),
            s.watch(keys.alive(keys.ROLE_ET, x), self.on_trainer_alive),
            s.declare_token(keys.alive(keys.ROLE_VI, x)),
        ]

    def start(self) -> None:
        """Once declared: take the newest model and Th if a trainer is up, or the cloud's newest global model."""
        x = self.intersection
        for key, handle in ((keys.edge_model(x), self.on_model), (keys.edge_threshold(x), self.on_threshold)):
            payload = get_latest(self.bus, key, timeout_s=2.0)
            if payload is not None:
                handle(payload)
        self.look_up_global()
        event(log, "vehicle_started", intersection=x, density=self.density, model_version=self.model_version,
              global_version=self.global_version, model_source=self.model_source, learn=self.cfg.vehicle.learn, run_id=self.run_id)

    def run(self) -> None:
        handles = self.declare()
        self.start()
        vc = self.cfg.vehicle
        try:
            if not self.wait_for_trainer():
                return
            episode = int(self.sim_clock // self.cfg.episode_seconds)  # resumed clocks resume the episode count
            while not self.stop and (vc.episodes == 0 or episode < vc.episodes):
                self.run_episode(episode)
                episode += 1
        finally:
            for h in reversed(handles):
                h.undeclare()

    def run_episode(self, episode: int) -> None:
        vc, dt = self.cfg.vehicle, self.cfg.world.dt
        world = World(self.cfg, [self.density], seed=[vc.seed * 100_003 + episode], engine=vc.engine)
        self.last_uploads.clear()  # vehicle ids are the episode's
        start = time.monotonic()
        steps = int(round(self.cfg.episode_seconds / dt))
        for i in range(steps):
            if not self.wait_for_trainer():
                event(log, "episode_cut", episode=episode, sim_time=round(world.time, 2))
                return  # a cut-short episode has no comparable metrics
            if i % 20 == 0:
                self.look_up_global()
            with self._lock:
                lineage = self.lineage
                policy, version, threshold = lineage.policy, lineage.model_version, self.pacing.threshold
                share = min(1.0, lineage.global_version / self.cfg.learning.dagger_rounds)
            # a model mode drives by the rule until the first model has arrived
            mode = vc.mode if policy is not None else "rule"
            exp = world.step(mode, policy if mode != "rule" else None, want_experience=vc.learn, model_share=share)
            if exp is not None and exp.state.shape[0]:
                self.upload(exp, episode, policy, version, threshold)
            if vc.snapshot_hz > 0 and time.monotonic() >= self._next_snapshot:
                self.publish_snapshot(world, episode)
            with self._lock:
                self.pacing.advance(dt)
            self.step_count += 1
            if self.step_count % CLOCK_EVERY_STEPS == 0:
                self.publish_clock()
            if vc.realtime:
                lag = start + (i + 1) * dt - time.monotonic()
                if lag > 0:
                    self.stop.wait(lag)
        self.shield_totals = [a + b for a, b in zip(self.shield_totals, world.shield_stats)]
        self.publish_clock()
        self.publish_metrics(episode, world)

    def publish_snapshot(self, world: World, episode: int) -> None:
        """A picture of the vehicles, at most `vehicle.snapshot_hz` a wall-clock second and only while a subscriber
        matches the key (Zenoh's matching status): with nobody watching it costs a clock read a step."""
        self._next_snapshot = time.monotonic() + 1.0 / self.cfg.vehicle.snapshot_hz
        if self.snapshot_publisher is None or not self.snapshot_publisher.matched():
            return
        rows = world.snapshot(0)
        n = min(rows["lane"].size, SNAPSHOT_MAX_VEHICLES)  # the nearest vehicles first would need a sort; never reached
        records = np.zeros(n, dtype=SNAPSHOT_VEHICLE)
        records["vehicle_id"] = rows["vehicle_id"][:n] & 0xFFFFFFFF
        for name in ("lane", "driver", "collided", "position", "velocity"):
            records[name] = rows[name][:n]
        w = self.cfg.world
        msg = Snapshot(intersection=self.intersection, run_id=self.run_id, sim_time=self.sim_clock, episode=episode,
                       lane_length=w.lane_length, conflict_offset=w.conflict_offset, model_version=self.model_version,
                       global_version=self.global_version, collided_total=int(world.tally.collided[0]), vehicles=records.tobytes())
        self.snapshot_publisher.put(encode(msg))
        self.snapshots_sent += 1

    def publish_clock(self) -> None:
        totals = self.counters.totals()
        msg = Clock(run_id=self.run_id, intersection=self.intersection, sim_time=self.sim_clock, generated=totals["generated"], uploaded=totals["uploaded"])
        self.bus.put(keys.edge_clock(self.intersection), encode(msg))

    def wait_for_trainer(self) -> bool:
        """Flow control: hold while the pacing core says so (no threshold yet, or more than max_lead_s ahead
        of the trainer); False when stopping. max_lead_s = 0 or not learning runs free."""
        self.resume_clock()
        waited = 0
        while (reason := self.hold_reason()) is not None:
            if waited % 100 == 0:  # every 0.5 s: re-announce our clock (a trainer that joined late missed it)
                self.publish_clock()
                if waited:
                    event(log, "waiting_for_trainer", logging.DEBUG, reason=reason, sim_clock=round(self.sim_clock, 2),
                          trained=round(self.trained_sim_time, 2))
            waited += 1
            if self.stop.wait(0.005):
                return False
            self.resume_clock()
        return not self.stop

    def hold_reason(self) -> str | None:
        with self._lock:
            return self.pacing.hold_reason()

    def resume_clock(self) -> None:
        """Once, at the first threshold: continue from the time the trainer has trained on (a restart)."""
        with self._lock:
            jumped_from = self.pacing.resume()
        if jumped_from is not None:
            event(log, "clock_resumed", sim_clock=round(jumped_from, 2), trained=round(self.trained_sim_time, 2))

    def upload(self, exp, episode: int, policy: NumpyPolicy | None, version: int, threshold: float | None) -> None:
        losses = None
        if policy is not None:  # the loss (π(s) − a_rule)² of Section IV; a model mode already ran π(s)
            predicted = exp.model_action if exp.model_action is not None else policy(exp.state)
            losses = (np.asarray(predicted, dtype=np.float64) - exp.rule_action) ** 2
        chosen = select_for_upload(losses, threshold)
        vids = [f"e{episode}v{v}" for v in exp.vehicle_id]
        keep = np.ones(len(vids), dtype=bool) if chosen is None else chosen
        lc = self.cfg.learning
        if lc.selection == "adaptive":
            seen, last_states, last_actions = self.last_uploads.lookup(exp.vehicle_id)
            change = novelty(exp.state, exp.rule_action, last_states, last_actions)
            keep &= adaptive_keep(change, seen, losses, lc.novelty_min_change, lc.novelty_high_loss)
            self.last_uploads.remember(exp.vehicle_id[keep], exp.state[keep], exp.rule_action[keep])
        for vid, k in zip(vids, keep):
            if not k:
                self.counters.add(vid, generated=1)
        if not keep.any():
            return
        records = experience_records(exp.state[keep], exp.rule_action[keep], None if losses is None else losses[keep],
                                     self.sim_clock, version, self.cfg.state.features)
        sent = [v for v, k in zip(vids, keep) if k]
        if self.cfg.vehicle.batched:
            payload = encode(ExperienceBatch(intersection=self.intersection, vehicle_ids=sent, records=records.tobytes()))
            self.bus.put(keys.experience_batch(self.intersection), payload)
            share = len(payload) // len(sent)
            for vid in sent:
                self.counters.add(vid, generated=1, uploaded=1, bytes_sent=share)
            return
        data, size, prefix = records.tobytes(), EXPERIENCE_RECORD.itemsize, keys.experience_prefix(self.intersection)
        for j, vid in enumerate(sent):  # vids are ours (e{episode}v{n}): the key needs no check per message
            self.bus.put(f"{prefix}{vid}/experience", data[j * size:(j + 1) * size])
            self.counters.add(vid, generated=1, uploaded=1, bytes_sent=size)

    def publish_metrics(self, episode: int, world: World) -> None:
        m = world.metrics()[0]
        totals = self.counters.totals()
        msg = EdgeMetrics(
            intersection=self.intersection,
            episode=episode,
            sim_time=self.sim_clock,
            model_version=self.model_version,
            global_version=self.global_version,
            **{k: m[k] for k in ("vehicles", "collided", "collision_ratio", "mean_velocity", "discomfort_sum", "discomfort_per_step", "waiting")},
            **totals,
        )
        self.bus.put(keys.edge_metrics(self.intersection), encode(msg))
        record = msg.model_dump(exclude={"schema_version", "kind"})
        self.episodes_done.append(record)
        event(log, "episode_done", **record)

    def stats(self) -> dict:
        return {
            "role": keys.ROLE_VI,
            "intersection": self.intersection,
            "density": self.density,
            "sim_clock": self.sim_clock,
            "model_version": self.model_version,
            "global_version": self.global_version,
            "model_source": self.model_source,
            "mode": self.cfg.vehicle.mode,
            "shield": dict(zip(("model_driven_steps", "vehicle_steps", "take_overs"), self.shield_totals)),
            **self.counters.totals(),
            "per_vehicle": self.counters.per_vehicle(),
            "episodes": list(self.episodes_done),
            "run_id": self.run_id,
            "snapshots_sent": self.snapshots_sent,
            "rejected": self.rejects.snapshot(),
        }
