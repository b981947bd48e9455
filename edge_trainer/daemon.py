"""The edge trainer daemon: stores its intersection's experience, imitates the rule, joins FL rounds.

Wiring only; the parts are pure: `rounds.RoundProtocol` (which run and rounds it takes part in, when it
redoes or resends, when it adopts a global model: the daemon decodes and checks each message, hands it
to the core under one lock and carries out what it decides), `store.ExperienceStore` (the persistent
experience database), `trainer.ImitationTrainer` (Eq. 7, the daemon's ``learner``) and
`trainer.eq13_threshold` (Eq. 13).

Pacing: the trainer takes ``learning.steps_per_sim_second`` gradient steps per simulated second of its
vehicles' clock, so results do not depend on CPU speed. Steps are taken only inside a round; a round
ends after ``federation.local_steps`` steps with a LocalUpdate to the aggregator. The simulated time its
steps stand for (``trained_sim_time``) rides on every Threshold, and the vehicles hold back when they
run too far ahead of it.

Cut off from the cloud (the aggregator's liveliness token gone after we took part in its run: a WAN
partition, a cloud router down), an idle trainer lets its site drive on: its trained time follows the
vehicles' clock at most at wall-clock pace, with no steps taken (``cut_off_sim_s``), so the vehicles
keep driving on the last model and their experience keeps being stored. When the aggregator is back,
the trainer asks for its open round and joins it, or, when that is the round it last finished (its
update may have been lost on the cut link), sends that update again; the aggregator counts one update
per trainer and round, so a copy that did arrive is refused as a duplicate (docs/DESIGN-CHOICES.md,
"WAN faults").

Trust boundary: every input is decoded by the codec, checked by :mod:`common.validation` and by the
stateful rules (here: a vehicle clock that runs backwards without a new run id, or past what this
trainer has trained plus the allowed lead; in the round core: rounds of another aggregator run or too
far from the last one taken part in), and refused and counted per kind and reason when it fails (docs/DESIGN-CHOICES.md,
"Round protocol").
"""

from __future__ import annotations

import logging
import threading
import time
from collections import deque
from pathlib import Path

import numpy as np

from common import keys, metrics
from common.bus import Bus, Handle, Message, get_latest, payload_bytes
from common.codec import CodecError, RejectCounter, decode_experiences, encode, weights_to_wire
from common.config import STRATEGY_NAMES, DUCFConfig
from common.messages import (EXPERIENCE_MARKER, EXPERIENCE_RECORD, EXPERIENCE_WIRE_VERSIONS, Clock, EdgeModel,
                             ExperienceBatch, GlobalModel, LocalUpdate, RoundStart, Threshold)
from common.model_file import load_checked
from common.policy import expected_shapes
from common.runtime import StopFlag, event
from common.signing import Signer
from common.state_layout import record_columns
from common.validation import (ROW_REASONS, Bounds, clock_problem, decode_model, experience_record_problems,
                               global_model_problem, round_start_problem)
from common.wire_limits import limits_from_config
from edge_trainer.rounds import Action, CloudChanged, Refuse, Resend, RoundProtocol, RunJoined, RunPosition, is_count
from edge_trainer.store import ExperienceStore
from edge_trainer.trainer import ImitationTrainer, eq13_threshold

log = logging.getLogger("ducf.trainer")
STEPS_PER_CHUNK = 25  # gradient steps between looks at the inbox and the wire
_EXPERIENCE_LEAF = "/experience"
_RECORD_SIZE = EXPERIENCE_RECORD.itemsize
_MAX_SINGLE_BYTES = 64 * _RECORD_SIZE  # a vehicle key carries one record; more is looked at only to name the error
RUN_LOOKUP_EVERY_S = 1.0  # at most one query for the aggregator's run per second, whatever arrives
KEEP_RECORDS = 1000  # update records kept for the stats file; older ones are in the log


class EdgeTrainer:
    """The adapter around the round core (``rounds``) and the learner: bus callbacks in, puts and a store out."""

    def __init__(self, cfg: DUCFConfig, bus: Bus, intersection: str, density: float, stop: StopFlag):
        if density <= 0:
            raise ValueError(f"density must be > 0, got {density}")
        self.cfg, self.bus, self.intersection, self.density, self.stop = cfg, bus, keys.check_id(intersection), density, stop
        self.bounds = Bounds.from_config(cfg)
        self.shapes = expected_shapes(cfg.learning.hidden)
        self._experience_prefix = keys.experience_prefix(self.intersection)
        self.store = ExperienceStore(Path(cfg.store.path) / f"{self.intersection}.sqlite", cfg.store.max_records, self.bounds)
        self.learner = ImitationTrainer(cfg.learning, seed=cfg.learning.seed)
        meta = self.store.get_meta
        self.learner.steps_taken = meta("train_steps", 0, is_count)
        if cfg.learning.init_model_file and self.learner.steps_taken == 0:  # a fresh trainer: start from the file
            self.start_from_file(cfg.learning.init_model_file)
        sim_time_ok = lambda v: type(v) in (int, float) and 0 <= v <= self.bounds.max_sim_time  # noqa: E731
        # the simulated time our steps stand for (what Threshold announces); older stores call it covered_sim_time
        self.trained_sim_time = float(meta("trained_sim_time", meta("covered_sim_time", 0.0, sim_time_ok), sim_time_ok))
        self.version = meta("model_version", 0, is_count)
        self.rounds = RoundProtocol(cfg.limits.max_round_step, RunPosition.read(meta), RUN_LOOKUP_EVERY_S)
        self.rng = np.random.default_rng(cfg.learning.seed + 7919 * int(self.store.total_added))
        self.rejects = RejectCounter(log, limits_from_config(cfg))
        self.signer = Signer.from_config(cfg)
        # form-checked experiences waiting for drain_inbox: one vehicle id per record, records as bytes blobs
        self.inbox_vehicles: list[str] = []
        self.inbox_blobs: list[bytes] = []
        self.clock = 0.0
        self.clock_run: str | None = None  # run id of the vehicle interactor whose clock we follow
        self.vehicle_counts = {"generated": 0, "uploaded": 0}
        self._features = cfg.state.features
        self._wire_version = EXPERIENCE_WIRE_VERSIONS[cfg.state.features]
        self.round_steps = 0  # of the round in progress (self.rounds.round)
        self.round_losses: list[float] = []
        self.threshold: float | None = None
        self.received = 0
        self.bytes_received = 0
        self.updates_sent: deque[dict] = deque(maxlen=KEEP_RECORDS)  # the newest rounds' updates (stats)
        self.forfeited_steps = 0
        self.stored_at_exit = len(self.store)
        self._model_payload = self._model_message()
        self._threshold_payload: bytes | None = None
        self._lock = threading.Lock()  # serializes the calls into self.rounds (bus threads and the loop)
        self._inbox_lock = threading.Lock()
        self.updates_resent = 0
        self.cut_off_sim_s = 0.0  # simulated seconds driven while cut off, with no steps taken
        self._last_pass = time.monotonic()

    def start_from_file(self, path: str) -> None:
        self.learner.load_arrays(load_checked(path, self.bounds, self.cfg.learning.hidden)[1])
        event(log, "model_loaded", path=str(path))

    # ------------------------------------------------------------------ wire inputs (the bus's threads)
    def on_experience(self, sample: Message) -> None:
        """One vehicle's experience record on its own key; its values are checked when the inbox is drained.

        The hot path: a key prefix test, one id check and a byte-level form check, no numpy per message.
        """
        metrics.received("experience")
        key = sample.key
        vid = key[len(self._experience_prefix):-len(_EXPERIENCE_LEAF)]
        if not (key.startswith(self._experience_prefix) and key.endswith(_EXPERIENCE_LEAF) and keys.is_id(vid)):
            return self.rejects.refuse("experience", "key_mismatch", key[:120])
        if len(sample.payload) > _MAX_SINGLE_BYTES:  # before copying it out of Zenoh's buffer
            return self.rejects.refuse("experience", "oversize", f"{len(sample.payload)} bytes")
        payload = payload_bytes(sample.payload)
        if not (len(payload) == _RECORD_SIZE and payload[0] == EXPERIENCE_MARKER and payload[1] == self._wire_version):
            try:
                decode_experiences(payload, self._features)
                reason, detail = "wire_form", "more than one record on a vehicle key"
            except CodecError as exc:
                reason, detail = exc.reason, exc
            return self.rejects.refuse("experience", reason, detail)
        self.enqueue([vid], payload)

    def on_experience_batch(self, sample: Message) -> None:
        payload = sample.payload  # its length is checked against the kind's cap before it is copied
        msg = self.rejects.decode(payload, ExperienceBatch, "experience_batch")
        if msg is None:
            return
        if msg.intersection != self.intersection:
            return self.rejects.refuse("experience_batch", "wrong_intersection", msg.intersection)
        try:
            decode_experiences(msg.records, self._features)
        except CodecError as exc:
            return self.rejects.refuse("experience_batch", exc.reason, exc)
        self.enqueue(list(msg.vehicle_ids), msg.records, len(payload))

    def enqueue(self, vehicle_ids: list[str], records: bytes, size: int | None = None) -> None:
        """Queue form-checked records for :meth:`drain_inbox`; refused past ``limits.max_inbox`` records."""
        with self._inbox_lock:
            if len(self.inbox_vehicles) + len(vehicle_ids) > self.cfg.limits.max_inbox:
                full = True
            else:
                full = False
                self.inbox_vehicles.extend(vehicle_ids)
                self.inbox_blobs.append(records)
                self.bytes_received += len(records) if size is None else size
        if full:
            self.rejects.refuse("experience", "inbox_full")

    def on_clock(self, sample: Message) -> None:
        msg = self.rejects.decode(sample.payload, Clock, "clock")
        if msg is None:
            return
        problem = "wrong_intersection" if msg.intersection != self.intersection else clock_problem(self.bounds, msg)
        lead = self.cfg.learning.max_lead_s
        if problem is None and msg.run_id == self.clock_run and msg.sim_time < self.clock:
            problem = "clock_backwards"  # a restart is announced by a new run id
        if problem is None and lead > 0 and msg.sim_time > self.trained_sim_time + lead + self.cfg.limits.clock_slack_s:
            problem = "clock_ahead_of_training"  # vehicles never run further ahead of our steps than that
        if problem is not None:
            return self.rejects.refuse("clock", problem, f"sim_time={msg.sim_time:.6g}")
        if msg.run_id != self.clock_run:
            event(log, "vehicle_run_seen", vehicle_run=msg.run_id, sim_time=msg.sim_time, previous_run=self.clock_run)
        self.clock, self.clock_run = msg.sim_time, msg.run_id
        self.vehicle_counts = {"generated": msg.generated, "uploaded": msg.uploaded}

    def on_round(self, payload: bytes, looked_up: bool = False) -> None:
        """A RoundStart, pushed or (``looked_up``) the reply to our own query of the aggregator's open round:
        checked here, decided by :meth:`RoundProtocol.on_round <edge_trainer.rounds.RoundProtocol.on_round>`."""
        got = decode_model(self.rejects, payload, RoundStart, "round_start", self.shapes,
                           lambda m, a: self.signer.problem(m) or round_start_problem(self.bounds, m, a, STRATEGY_NAMES))
        if got is not None:
            with self._lock:
                actions = self.rounds.on_round(*got, looked_up=looked_up)
            self.carry_out(actions)

    def on_global(self, payload: bytes) -> None:
        """A round's global model: checked here, kept by the core for adoption once we are idle if it is of
        our run and newer than ours (the last round's reaches the vehicles this way)."""
        got = decode_model(self.rejects, payload, GlobalModel, "global_model", self.shapes,
                           lambda m, a: self.signer.problem(m) or global_model_problem(self.bounds, m, a))
        if got is not None:
            with self._lock:
                actions = self.rounds.on_global(*got)
            self.carry_out(actions)

    def on_aggregator_alive(self, key: str, reachable: bool) -> None:
        with self._lock:
            actions = self.rounds.on_aggregator(reachable)
        self.carry_out(actions)

    def carry_out(self, actions: tuple[Action, ...]) -> None:
        """Do what the round protocol decided on a message or an event (outside the lock: these put and log)."""
        for action in actions:
            match action:
                case Refuse(kind, reason, detail):
                    self.rejects.refuse(kind, reason, detail)
                case RunJoined(run_id, previous_run, r):
                    event(log, "run_joined", run_id=run_id, previous_run=previous_run, round=r)
                    self.persist()
                case Resend(payload, r):
                    self.bus.put(keys.cloud_update(self.intersection), payload)
                    self.updates_resent += 1
                    event(log, "update_resent", round=r)
                case CloudChanged(reachable, last_round, in_round):
                    event(log, "cloud_reachable" if reachable else "cloud_lost", logging.INFO if reachable else logging.WARNING,
                          last_round=last_round, in_round=in_round)

    # ------------------------------------------------------------------ the loop
    def declare(self) -> list[Handle]:
        """Everything the trainer declares on its bus, its liveliness token last (undeclare in reverse)."""
        s, x = self.bus, self.intersection
        return [
            s.subscribe(keys.experience_all(x), self.on_experience),
            s.subscribe(keys.experience_batch(x), self.on_experience_batch),
            s.subscribe(keys.edge_clock(x), self.on_clock),
            s.subscribe(keys.CLOUD_ROUND, lambda m: self.on_round(m.payload)),
            s.subscribe(keys.cloud_model(), lambda m: self.on_global(m.payload)),
            s.serve(keys.edge_model(x), lambda _params: self._model_payload),
            s.serve(keys.edge_threshold(x), lambda _params: self._threshold_payload),
            s.watch(keys.alive_role(keys.ROLE_CA), self.on_aggregator_alive),
            s.declare_token(keys.alive(keys.ROLE_ET, x)),
        ]

    def start(self) -> None:
        """Once declared: find the aggregator's run and its newest global model (a restart picks them up),
        then announce our model and Th."""
        event(log, "trainer_started", intersection=self.intersection, density=self.density, stored=len(self.store),
              train_steps=self.learner.steps_taken, last_round=self.rounds.last_round)
        self.look_up_run(timeout_s=2.0)
        payload = get_latest(self.bus, keys.cloud_model(), timeout_s=1.0)
        if payload is not None:
            self.on_global(payload)
            self.maybe_adopt_global()
        self.publish_model()
        self.publish_threshold()

    def run(self) -> None:
        handles = self.declare()
        self.start()
        try:
            idle = 0
            while not self.stop:
                self.drain_inbox()
                self.look_up_run()
                self.maybe_start_round()
                self.maybe_adopt_global()
                if self.train_chunk():
                    idle = 0
                    continue
                self.let_time_pass()
                idle += 1
                if idle % 100 == 0:  # every 0.5 s idle: re-announce Th and our progress (a message can be lost
                    self.publish_threshold()  # while the router is away, and the vehicles wait on it)
                self.stop.wait(0.005)
        finally:
            self.drain_inbox()
            self.persist()
            self.stored_at_exit = len(self.store)
            for h in reversed(handles):
                h.undeclare()
            self.store.close()

    def drain_inbox(self) -> None:
        """Check every queued record's values at once (vectorized), refuse the bad ones, store the rest in one transaction.

        This is the one bounds check of a received row: the store takes the rows that pass it as they are."""
        with self._inbox_lock:
            vehicles, blobs = self.inbox_vehicles, self.inbox_blobs
            self.inbox_vehicles, self.inbox_blobs = [], []
        if not vehicles:
            return
        records = np.frombuffer(b"".join(blobs), dtype=EXPERIENCE_RECORD)
        problems = experience_record_problems(self.bounds, records)
        for p in problems[problems >= 0]:
            self.rejects.refuse("experience", ROW_REASONS[p])
        ok = problems < 0
        if not ok.any():
            return
        good = record_columns(records[ok])
        self.store.add(good.states, good.rule_actions, good.sim_times, [v for v, keep in zip(vehicles, ok) if keep],
                       good.losses)
        self.received += int(ok.sum())

    def look_up_run(self, timeout_s: float = 1.0) -> None:
        """Ask the aggregator for its open round (and so its run) when the core says it is due."""
        with self._lock:
            due = self.rounds.take_lookup(time.monotonic())
        if due:
            payload = get_latest(self.bus, keys.CLOUD_ROUND, timeout_s=timeout_s)
            if payload is not None:
                self.on_round(payload, looked_up=True)

    def maybe_start_round(self) -> None:
        with self._lock:
            abandoned = self.rounds.round
            start = self.rounds.start_pending_round()
        if start is None:
            return
        if abandoned is not None:
            event(log, "round_abandoned", logging.WARNING, round=abandoned.round, steps=self.round_steps)
        self.round_steps, self.round_losses = 0, []
        event(log, "round_started", round=start.msg.round, global_version=start.msg.global_version, stored=len(self.store))
        self.adopt(start.arrays)

    def maybe_adopt_global(self) -> None:
        with self._lock:
            adoption = self.rounds.take_global()
        if adoption is not None:
            event(log, "global_adopted", round=adoption.msg.round, global_version=adoption.msg.version)
            self.adopt(adoption.arrays)

    def adopt(self, arrays) -> None:
        """Start from a global model the core has just taken (and set ``global_version`` for): load it,
        tell the vehicles, persist.

        One path for the two messages that carry global weights: the aggregator sends the model it
        aggregated in round r twice, as GlobalModel r (for the vehicles and idle trainers; after a run's
        last round it is the only copy) and as the weights of RoundStart r+1 (so that every trainer of
        round r+1 starts from the same point, one that missed GlobalModel r or joined late included).
        The arrays were checked on receipt (:func:`common.validation.decode_model`).
        """
        self.learner.load_arrays(arrays)
        self.publish_model()
        self.persist()

    def train_chunk(self) -> bool:
        """Take the gradient steps the vehicles' clock allows; False when there was nothing to do."""
        r = self.rounds.round
        if r is None:
            return False
        rate = self.cfg.learning.steps_per_sim_second
        budget = int((self.clock - self.trained_sim_time) * rate + 1e-9)
        todo = min(budget, self.cfg.federation.local_steps - self.round_steps, STEPS_PER_CHUNK)
        if todo <= 0:
            return False
        batch = self.cfg.learning.batch_size
        if len(self.store) < batch:  # too little experience yet: these steps are forfeited, time moves on
            self.forfeited_steps += todo
            self.trained_sim_time += todo / rate
            self.persist()
            self.publish_threshold()
            return True
        for _ in range(todo):
            states, actions = self.store.sample(self.rng, batch)
            loss, per_sample = self.learner.train_step(states, actions)
            self.round_losses.append(loss)
            # Eq. 13 from each training batch: the ⌊p·B⌋-th smallest loss (0-based)
            self.threshold = eq13_threshold(per_sample, self.cfg.learning.discard_factor)
        self.round_steps += todo
        self.trained_sim_time += todo / rate
        if self.learner.steps_taken % self.cfg.learning.publish_every < todo:
            self.publish_model()
        self.persist()  # before Th announces the progress: a restart never claims less than the vehicles saw
        self.publish_threshold()
        if self.round_steps >= self.cfg.federation.local_steps:
            self.finish_round(r)
        return True

    def let_time_pass(self) -> None:
        """Cut off from the cloud and idle: move the trained time towards the vehicles' clock, at most as
        fast as the wall clock, so the site keeps driving and storing experience without training."""
        now = time.monotonic()
        if now - self._last_pass < 0.1:  # ten passes a second: each one persists and announces
            return
        elapsed, self._last_pass = min(now - self._last_pass, 1.0), now
        if not self.rounds.cut_off_and_idle():
            return
        step = min(self.clock - self.trained_sim_time, elapsed)
        if step <= 0:
            return
        self.trained_sim_time += step
        self.cut_off_sim_s += step
        self.persist()
        self.publish_threshold()

    def finish_round(self, r: RoundStart) -> None:
        train_loss = float(np.mean(self.round_losses)) if self.round_losses else 0.0
        msg = self.signer.sign(LocalUpdate(
            run_id=r.run_id,
            round=r.round,
            intersection=self.intersection,
            weights=self._weights(),
            density=self.density,
            samples=len(self.store),
            train_loss=train_loss,
            steps=self.round_steps,
            state_features=self._features,
        ))
        payload = encode(msg)
        self.bus.put(keys.cloud_update(self.intersection), payload)
        record = {"round": r.round, "train_loss": train_loss, "samples": len(self.store), "steps": self.round_steps,
                  "train_steps_total": self.learner.steps_taken, "bytes": len(payload)}
        self.updates_sent.append(record)
        event(log, "update_sent", intersection=self.intersection, **record)
        with self._lock:
            self.rounds.round_finished(r, payload)
        self.persist()

    # ------------------------------------------------------------------ outputs
    def _weights(self):
        return weights_to_wire(self.learner.arrays())

    def _model_message(self) -> bytes:
        return encode(self.signer.sign(EdgeModel(intersection=self.intersection, version=self.version, global_version=self.rounds.global_version,
                                                 weights=self._weights(), state_features=self._features)))

    def publish_model(self) -> None:
        self.version += 1
        self._model_payload = self._model_message()
        self.bus.put(keys.edge_model(self.intersection), self._model_payload)

    def publish_threshold(self) -> None:
        msg = Threshold(
            intersection=self.intersection,
            threshold=self.threshold,
            model_version=self.version,
            trained_sim_time=self.trained_sim_time,
            train_steps=self.learner.steps_taken,
        )
        self._threshold_payload = encode(msg)
        self.bus.put(keys.edge_threshold(self.intersection), self._threshold_payload)

    def persist(self) -> None:
        with self._lock:
            position = self.rounds.position
        self.store.set_meta_many({"train_steps": self.learner.steps_taken, "trained_sim_time": self.trained_sim_time,
                                  "model_version": self.version, **position.meta()})

    def stats(self) -> dict:
        return {
            "role": keys.ROLE_ET,
            "intersection": self.intersection,
            "density": self.density,
            "received": self.received,
            "bytes_received": self.bytes_received,
            "stored": self.stored_at_exit,
            "store_rows": len(self.store),  # now (`stored` is the count at exit)
            "store_bytes": self.store.disk_bytes(),
            "train_steps": self.learner.steps_taken,
            "forfeited_steps": self.forfeited_steps,
            "model_version": self.version,
            "global_version": self.rounds.global_version,
            "last_round": self.rounds.last_round,
            "updates": list(self.updates_sent),
            "vehicle_counts": self.vehicle_counts,
            "run_id": self.rounds.run_id,
            "in_run": self.rounds.in_run,
            "cloud_reachable": self.rounds.cloud_reachable,
            "cut_off_sim_s": round(self.cut_off_sim_s, 2),
            "updates_resent": self.updates_resent,
            "rejected": self.rejects.snapshot(),
            "quarantined": dict(self.store.quarantined),
        }
