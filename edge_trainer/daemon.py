"""The edge trainer daemon: stores its intersection's experience, imitates the rule, joins FL rounds.

Wiring only; the parts are pure: `store.ExperienceStore` (the persistent experience database),
`trainer.ImitationTrainer` (Eq. 7) and `trainer.eq13_threshold` (Eq. 13).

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
stateful rules here (a vehicle clock that runs backwards without a new run id, or past what this
trainer has trained plus the allowed lead; rounds of another aggregator run or too far from the last
one taken part in), and refused and counted per kind and reason when it fails (docs/DESIGN-CHOICES.md,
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
from common.bus import Bus, Message, get_latest, payload_bytes
from common.codec import CodecError, RejectCounter, decode_experiences, encode, weights_to_wire, wire_to_arrays
from common.config import STRATEGY_NAMES, DUCFConfig
from common.messages import (EXPERIENCE_MARKER, EXPERIENCE_RECORD, EXPERIENCE_WIRE_VERSIONS, STATE_DIM, Clock, EdgeModel,
                             ExperienceBatch, GlobalModel, LocalUpdate, RoundStart, Threshold)
from common.model_file import load_checked
from common.policy import expected_shapes
from common.runtime import StopFlag, event
from common.signing import Signer
from common.validation import (ROW_REASONS, Bounds, clock_problem, decode_model, experience_record_problems,
                               global_model_problem, round_start_problem)
from common.wire_limits import limits_from_config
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
    def __init__(self, cfg: DUCFConfig, bus: Bus, intersection: str, density: float, stop: StopFlag):
        if density <= 0:
            raise ValueError(f"density must be > 0, got {density}")
        self.cfg, self.bus, self.intersection, self.density, self.stop = cfg, bus, keys.check_id(intersection), density, stop
        self.bounds = Bounds.from_config(cfg)
        self.shapes = expected_shapes(cfg.learning.hidden)
        self._experience_prefix = keys.experience_prefix(self.intersection)
        self.store = ExperienceStore(Path(cfg.store.path) / f"{self.intersection}.sqlite", cfg.store.max_records, self.bounds)
        self.trainer = ImitationTrainer(cfg.learning, seed=cfg.learning.seed)
        meta = self.store.get_meta
        count_ok = lambda v: type(v) is int and 0 <= v <= 2**40  # noqa: E731
        self.trainer.step = meta("train_steps", 0, count_ok)
        if cfg.learning.init_model_file and self.trainer.step == 0:  # a fresh trainer: start from the file
            self.start_from_file(cfg.learning.init_model_file)
        self.covered = float(meta("covered_sim_time", 0.0, lambda v: type(v) in (int, float) and 0 <= v <= self.bounds.max_sim_time))
        self.version = meta("model_version", 0, count_ok)
        self.global_version = meta("global_version", 0, count_ok)  # of the global model our weights start from
        self.last_round = meta("last_round", -1, lambda v: type(v) is int and -1 <= v <= 2**40)
        self.run_id: str | None = meta("run_id", None, lambda v: v is None or (isinstance(v, str) and len(v) == 16))
        self.in_run = False  # since this process started, a round start or global model of our run was accepted (health)
        self.rng = np.random.default_rng(cfg.learning.seed + 7919 * int(self.store.total_added))
        self.rejects = RejectCounter(log, limits_from_config(cfg))
        self.signer = Signer.from_config(cfg)
        # form-checked experiences waiting for drain_inbox: one vehicle id per record, records as bytes blobs
        self.inbox_vehicles: list[str] = []
        self.inbox_blobs: list[bytes] = []
        self.clock = 0.0
        self.clock_run: str | None = None  # run id of the vehicle interactor whose clock we follow
        self.vehicle_counts = {"generated": 0, "uploaded": 0}
        self.pending_round: RoundStart | None = None
        self.pending_global: tuple[GlobalModel, dict] | None = None
        self._features = cfg.state.features
        self._wire_version = EXPERIENCE_WIRE_VERSIONS[cfg.state.features]
        self.round: RoundStart | None = None
        self.round_steps = 0
        self.round_losses: list[float] = []
        self.threshold: float | None = None
        self.received = 0
        self.bytes_received = 0
        self.updates_sent: deque[dict] = deque(maxlen=KEEP_RECORDS)  # the newest rounds' updates (stats)
        self.forfeited_steps = 0
        self.stored_at_exit = len(self.store)
        self._model_payload = self._model_message()
        self._threshold_payload: bytes | None = None
        self._lock = threading.Lock()
        self._inbox_lock = threading.Lock()
        self._run_lookup_due = True  # ask the aggregator which run it is in: at start and when it (re)appears
        self._last_lookup = -RUN_LOOKUP_EVERY_S
        self.cloud_reachable = False  # the aggregator's liveliness token is seen
        self._last_update: bytes | None = None  # the last LocalUpdate sent, for its round only
        self._resend_due = False  # the cloud came back: resend it if the aggregator's open round is still that one
        self.updates_resent = 0
        self.cut_off_sim_s = 0.0  # simulated seconds driven while cut off, with no steps taken
        self._last_pass = time.monotonic()

    def start_from_file(self, path: str) -> None:
        self.trainer.load_arrays(load_checked(path, self.bounds, self.cfg.learning.hidden)[1])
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
        if problem is None and lead > 0 and msg.sim_time > self.covered + lead + self.cfg.limits.clock_slack_s:
            problem = "clock_ahead_of_training"  # vehicles never run further ahead of our steps than that
        if problem is not None:
            return self.rejects.refuse("clock", problem, f"sim_time={msg.sim_time:.6g}")
        if msg.run_id != self.clock_run:
            event(log, "vehicle_run_seen", vehicle_run=msg.run_id, sim_time=msg.sim_time, previous_run=self.clock_run)
        self.clock, self.clock_run = msg.sim_time, msg.run_id
        self.vehicle_counts = {"generated": msg.generated, "uploaded": msg.uploaded}

    def on_round(self, payload: bytes, looked_up: bool = False) -> None:
        """A RoundStart, pushed or (``looked_up``) the reply to our own query of the aggregator's open round.

        Pushed rounds must belong to our run and lie within ``limits.max_round_step`` of the last round we
        took part in. A pushed round of another run is refused and makes us ask the aggregator; its
        reply is the one way to join a run (a fresh aggregator's, or one that went on while we were down).
        """
        got = decode_model(self.rejects, payload, RoundStart, "round_start", self.shapes,
                           lambda m, a: self.signer.problem(m) or round_start_problem(self.bounds, m, a, STRATEGY_NAMES))
        if got is None:
            return
        msg, problem, resend = got[0], None, None
        if problem is None and not looked_up and msg.run_id != self.run_id:
            self._run_lookup_due = True
            if self.run_id is None:
                return  # not in any run yet: the lookup will join the aggregator's
            problem = "other_run"
        with self._lock:
            if problem is None and not looked_up and not (
                    self.last_round <= msg.round <= self.newest_round() + self.cfg.limits.max_round_step):
                problem = "round_out_of_step"
            if problem is None:
                if msg.run_id != self.run_id:  # joining a run: its rounds count from scratch
                    event(log, "run_joined", run_id=msg.run_id, previous_run=self.run_id, round=msg.round)
                    self.run_id, self.last_round = msg.run_id, -1
                    self.round = None
                    self._last_update = None
                    self.persist()
                # an idle trainer also redoes its last round when the aggregator re-runs (re-pushes) a round it
                # lost; a looked-up copy of a round we already finished is only the aggregator still waiting
                redo_ok = not looked_up
                fresh = (msg.round > self.round.round if self.round is not None
                         else msg.round > self.last_round or (redo_ok and msg.round == self.last_round))
                if fresh:
                    self.pending_round = msg
                elif looked_up and self.round is None and msg.round == self.last_round and self._resend_due:
                    resend = self._last_update  # sent while cut off, perhaps: the aggregator still waits for it
                self.in_run = True
                if looked_up:
                    self._resend_due = False
        if problem is not None:
            self.rejects.refuse("round_start", problem, f"round={msg.round}")
        if resend is not None:
            self.bus.put(keys.cloud_update(self.intersection), resend)
            self.updates_resent += 1
            event(log, "update_resent", round=msg.round)

    def on_global(self, payload: bytes) -> None:
        """A round's global model: adopted, once we are idle, if it is of our run and newer than ours (the
        last round's reaches the vehicles this way; the others also start the next round)."""
        got = decode_model(self.rejects, payload, GlobalModel, "global_model", self.shapes,
                           lambda m, a: self.signer.problem(m) or global_model_problem(self.bounds, m, a))
        if got is None:
            return
        (msg, arrays), problem = got, None
        with self._lock:
            if msg.run_id != self.run_id:
                self._run_lookup_due = True  # the reply to our lookup decides which run we are in
                if self.run_id is None:
                    return  # not in any run yet (just started): nothing to refuse
                problem = "other_run"
            elif not msg.round <= self.newest_round() + self.cfg.limits.max_round_step:
                problem = "round_out_of_step"
            if problem is None and msg.version < self.global_version:
                problem = "older_version"  # a replay: the aggregator's versions only grow within a run
            if problem is None:
                self.in_run = True  # the aggregator's run is ours (after its last round, its model says so)
            if problem is None and msg.version > self.global_version:
                self.pending_global = (msg, arrays)
        if problem is not None:
            self.rejects.refuse("global_model", problem, f"round={msg.round} version={msg.version}")

    def newest_round(self) -> int:
        """The newest round we finished, train or are about to: a round joined by lookup (after a cut, say)
        counts before it is finished, so the rounds pushed after it are in step."""
        return max(self.last_round, -1 if self.round is None else self.round.round,
                   -1 if self.pending_round is None else self.pending_round.round)

    def maybe_adopt_global(self) -> None:
        with self._lock:
            if self.round is not None or self.pending_global is None:
                return  # a round in progress trains from its own start; the newest global comes with the next
            (msg, arrays), self.pending_global = self.pending_global, None
            if msg.version <= self.global_version:
                return
        self.trainer.load_arrays(arrays)
        self.global_version = msg.version
        event(log, "global_adopted", round=msg.round, global_version=msg.version)
        self.publish_model()
        self.persist()

    def on_aggregator_alive(self, key: str, reachable: bool) -> None:
        if reachable:
            self._run_lookup_due = True
        if reachable and not self.cloud_reachable:
            self._resend_due = True
        if reachable != self.cloud_reachable:
            event(log, "cloud_reachable" if reachable else "cloud_lost", logging.INFO if reachable else logging.WARNING,
                  last_round=self.last_round, in_round=self.round is not None)
        self.cloud_reachable = reachable


    # ------------------------------------------------------------------ the loop
    def run(self) -> None:
        s, x = self.bus, self.intersection
        handles = [
            s.subscribe(keys.experience_all(x), self.on_experience),
            s.subscribe(keys.experience_batch(x), self.on_experience_batch),
            s.subscribe(keys.edge_clock(x), self.on_clock),
            s.subscribe(keys.CLOUD_ROUND, lambda m: self.on_round(m.payload)),
            s.subscribe(keys.cloud_model(), lambda m: self.on_global(m.payload)),
            s.serve(keys.edge_model(x), lambda _params: self._model_payload),
            s.serve(keys.edge_threshold(x), lambda _params: self._threshold_payload),
            s.watch(keys.alive_role(keys.ROLE_CA), self.on_aggregator_alive),
        ]
        token = s.declare_token(keys.alive(keys.ROLE_ET, x))
        event(log, "trainer_started", intersection=x, density=self.density, stored=len(self.store),
              train_steps=self.trainer.step, last_round=self.last_round)
        self.look_up_run(timeout_s=2.0)
        payload = get_latest(s, keys.cloud_model(), timeout_s=1.0)  # a restart picks up the newest global model
        if payload is not None:
            self.on_global(payload)
            self.maybe_adopt_global()
        self.publish_model()
        self.publish_threshold()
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
            token.undeclare()
            for h in handles:
                h.undeclare()
            self.store.close()

    def drain_inbox(self) -> None:
        """Check every queued record's values at once (vectorized), refuse the bad ones, store the rest in one transaction."""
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
        good = records[ok]
        values = good["values"]
        self.store.add(values[:, :STATE_DIM], values[:, STATE_DIM], good["sim_time"],
                       [v for v, keep in zip(vehicles, ok) if keep], values[:, STATE_DIM + 1])
        self.received += int(ok.sum())

    def look_up_run(self, timeout_s: float = 1.0) -> None:
        """Ask the aggregator for its open round (and so its run) when due, at most once a second."""
        now = time.monotonic()
        if not self._run_lookup_due or now - self._last_lookup < RUN_LOOKUP_EVERY_S:
            return
        self._run_lookup_due, self._last_lookup = False, now
        payload = get_latest(self.bus, keys.CLOUD_ROUND, timeout_s=timeout_s)
        if payload is not None:
            self.on_round(payload, looked_up=True)

    def maybe_start_round(self) -> None:
        with self._lock:
            msg, self.pending_round = self.pending_round, None
        if msg is None:
            return
        self.trainer.load_arrays(wire_to_arrays(msg.weights, self.shapes))  # checked on receipt
        if self.round is not None:
            event(log, "round_abandoned", logging.WARNING, round=self.round.round, steps=self.round_steps)
        self.round, self.round_steps, self.round_losses = msg, 0, []
        self.global_version = msg.global_version
        event(log, "round_started", round=msg.round, global_version=msg.global_version, stored=len(self.store))
        self.publish_model()

    def train_chunk(self) -> bool:
        """Take the gradient steps the vehicles' clock allows; False when there was nothing to do."""
        if self.round is None:
            return False
        rate = self.cfg.learning.steps_per_sim_second
        budget = int((self.clock - self.covered) * rate + 1e-9)
        todo = min(budget, self.cfg.federation.local_steps - self.round_steps, STEPS_PER_CHUNK)
        if todo <= 0:
            return False
        batch = self.cfg.learning.batch_size
        if len(self.store) < batch:  # too little experience yet: these steps are forfeited, time moves on
            self.forfeited_steps += todo
            self.covered += todo / rate
            self.persist()
            self.publish_threshold()
            return True
        for _ in range(todo):
            states, actions = self.store.sample(self.rng, batch)
            loss, per_sample = self.trainer.train_step(states, actions)
            self.round_losses.append(loss)
            # Eq. 13 from each training batch: the ⌊p·B⌋-th smallest loss (0-based)
            self.threshold = eq13_threshold(per_sample, self.cfg.learning.discard_factor)
        self.round_steps += todo
        self.covered += todo / rate
        if self.trainer.step % self.cfg.learning.publish_every < todo:
            self.publish_model()
        self.persist()  # before Th announces the progress: a restart never claims less than the vehicles saw
        self.publish_threshold()
        if self.round_steps >= self.cfg.federation.local_steps:
            self.finish_round()
        return True

    def let_time_pass(self) -> None:
        """Cut off from the cloud and idle: move the trained time towards the vehicles' clock, at most as
        fast as the wall clock, so the site keeps driving and storing experience without training."""
        now = time.monotonic()
        if now - self._last_pass < 0.1:  # ten passes a second: each one persists and announces
            return
        elapsed, self._last_pass = min(now - self._last_pass, 1.0), now
        if self.cloud_reachable or self.run_id is None or self.round is not None or self.pending_round is not None:
            return
        step = min(self.clock - self.covered, elapsed)
        if step <= 0:
            return
        self.covered += step
        self.cut_off_sim_s += step
        self.persist()
        self.publish_threshold()

    def finish_round(self) -> None:
        r = self.round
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
        payload = self._last_update = encode(msg)
        self.bus.put(keys.cloud_update(self.intersection), payload)
        record = {"round": r.round, "train_loss": train_loss, "samples": len(self.store), "steps": self.round_steps,
                  "train_steps_total": self.trainer.step, "bytes": len(payload)}
        self.updates_sent.append(record)
        event(log, "update_sent", intersection=self.intersection, **record)
        self.last_round, self.round = r.round, None
        self.persist()

    # ------------------------------------------------------------------ outputs
    def _weights(self):
        return weights_to_wire(self.trainer.arrays())

    def _model_message(self) -> bytes:
        return encode(self.signer.sign(EdgeModel(intersection=self.intersection, version=self.version, global_version=self.global_version,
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
            trained_sim_time=self.covered,
            train_steps=self.trainer.step,
        )
        self._threshold_payload = encode(msg)
        self.bus.put(keys.edge_threshold(self.intersection), self._threshold_payload)

    def persist(self) -> None:
        self.store.set_meta_many({"train_steps": self.trainer.step, "covered_sim_time": self.covered,
                                  "model_version": self.version, "global_version": self.global_version,
                                  "last_round": self.last_round, "run_id": self.run_id})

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
            "train_steps": self.trainer.step,
            "forfeited_steps": self.forfeited_steps,
            "model_version": self.version,
            "global_version": self.global_version,
            "last_round": self.last_round,
            "updates": list(self.updates_sent),
            "vehicle_counts": self.vehicle_counts,
            "run_id": self.run_id,
            "in_run": self.in_run,
            "cloud_reachable": self.cloud_reachable,
            "cut_off_sim_s": round(self.cut_off_sim_s, 2),
            "updates_resent": self.updates_resent,
            "rejected": self.rejects.snapshot(),
            "quarantined": dict(self.store.quarantined),
        }
