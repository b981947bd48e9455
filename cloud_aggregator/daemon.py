"""The cloud aggregator daemon: federated rounds with a deadline and a quorum, density-aware by default.

Round r: publish RoundStart(r, global weights) → collect LocalUpdates from the live edge trainers →
when all have arrived, or at the deadline with a quorum, aggregate with the configured strategy and the
server step (docs/ARCHITECTURE.md, "Learning") → checkpoint → publish the GlobalModel. An update for another round is
not open: it is refused and counted. After a restart it resumes at the round after its last checkpoint.

Rounds belong to one *run*: an id chosen at the aggregator's first start, kept in its checkpoint
directory (``run_id``) and on every RoundStart, LocalUpdate and GlobalModel, so a resumed aggregator
continues its run and a stale or forged update of another run is refused (docs/DESIGN-CHOICES.md,
"Round protocol"). Updates are also refused, and counted per reason, when they fail
:func:`common.validation.local_update_problem` or come from an intersection that is neither live nor
expected in the round.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import threading
import time
from pathlib import Path

from common import keys, metrics
from common.bus import Bus, Message
from common.codec import RejectCounter, encode, weights_to_wire
from common.config import DUCFConfig
from common.messages import GlobalModel, LocalUpdate, RoundStart
from common.policy import expected_shapes, initial_arrays
from common.runtime import EXIT_QUORUM, GaveUp, StopFlag, event, wait_until
from common.signing import Signer
from common.validation import Bounds, decode_model, local_update_problem
from common.wire_limits import limits_from_config
from cloud_aggregator.checkpoint import Checkpoint, load_latest_checkpoint, save_checkpoint
from cloud_aggregator.strategies import FitResult, make_strategy

log = logging.getLogger("ducf.aggregator")


class QuorumError(GaveUp):
    """Rounds kept missing their quorum: too few edge trainers answered (exit code 4)."""

    exit_code = EXIT_QUORUM


def load_or_create_run_id(directory: str | Path) -> str:
    """The run id kept in ``directory/run_id``; a new random one (written atomically) when there is none
    or it is unreadable, so a restart before the first checkpoint still continues the same run."""
    path = Path(directory) / "run_id"
    try:
        text = path.read_text().strip()
        if re.fullmatch(r"[0-9a-f]{16}", text):
            return text
        log.warning("run id file %s is unusable; starting a new run", path)
    except OSError:
        pass
    run_id = secrets.token_hex(8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".run_id.{os.getpid()}.tmp")
    tmp.write_text(run_id + "\n")
    os.replace(tmp, path)
    return run_id


class CloudAggregator:
    def __init__(self, cfg: DUCFConfig, bus: Bus, stop: StopFlag):
        self.cfg, self.bus, self.stop = cfg, bus, stop
        fed = cfg.federation
        self.strategy = make_strategy(fed.strategy, trim_fraction=fed.trim_fraction, update_norm_bound=fed.update_norm_bound)
        self.bounds = Bounds.from_config(cfg)
        self.run_id = load_or_create_run_id(fed.checkpoint_dir)
        self.shapes = expected_shapes(cfg.learning.hidden)
        self.rejects = RejectCounter(log, limits_from_config(cfg))
        self.signer = Signer.from_config(cfg)
        ckpt = load_latest_checkpoint(fed.checkpoint_dir, self.shapes, self.bounds.max_weight_abs,
                                      on_quarantine=lambda path, why: self.rejects.refuse("checkpoint", "quarantined", why))
        if ckpt is None:
            self.arrays = initial_arrays(cfg.learning.seed, cfg.learning.hidden)
            self.next_round, self.version = 0, 0
        else:
            self.arrays, self.next_round, self.version = ckpt.arrays, ckpt.round + 1, ckpt.version
        self.resumed_from = None if ckpt is None else ckpt.round
        self.alive_trainers: set[str] = set()
        self.expected: set[str] = set()  # the live trainers when the open round started
        self.results: dict[str, FitResult] = {}
        self.open_round: int | None = None
        self.history: list[dict] = []
        self._lock = threading.Lock()
        self._round_payload: bytes | None = None

    # ------------------------------------------------------------------ wire inputs
    def on_update(self, sample: Message) -> None:
        try:
            sender = keys.parse_cloud_update_key(sample.key)
        except ValueError:  # a key chunk that is not an id (ducf/cloud/update/a.b, a 60 kB name)
            return self.rejects.refuse("local_update", "bad_key", sample.key[:120])
        got = decode_model(self.rejects, sample.payload, LocalUpdate, "local_update", self.shapes,
                           lambda m, a: "key_mismatch" if sender != m.intersection
                           else self.signer.problem(m) or local_update_problem(self.bounds, m, a))
        if got is None:
            return
        (msg, arrays), problem = got, None
        if msg.run_id != self.run_id:
            problem = "other_run"
        with self._lock:
            if problem is None and msg.round != self.open_round:
                problem = "round_not_open"
            if problem is None and msg.intersection not in self.alive_trainers | self.expected:
                problem = "unknown_intersection"
            if problem is None and msg.intersection in self.results:
                problem = "duplicate_update"  # the first update of a round counts; a replayed or forged second does not
            if problem is None:
                self.results[msg.intersection] = FitResult(msg.intersection, arrays, msg.density, msg.samples, msg.train_loss)
        if problem is not None:
            return self.rejects.refuse("local_update", problem, f"intersection={msg.intersection} round={msg.round}")
        event(log, "update_received", round=msg.round, intersection=msg.intersection, samples=msg.samples, train_loss=msg.train_loss)

    def on_alive(self, key: str, up: bool) -> None:
        try:
            role, node = keys.parse_alive_key(key)
        except ValueError:
            return self.rejects.refuse("alive", "bad_key", key[:120])
        if role != keys.ROLE_ET:
            return
        with self._lock:
            if not up:
                self.alive_trainers.discard(node)
            elif len(self.alive_trainers) < self.cfg.limits.max_trainers:
                self.alive_trainers.add(node)
            else:
                self.rejects.refuse("alive", "too_many_trainers", node)

    def newest_model(self) -> bytes:
        """What a get on ducf/cloud/model answers: the newest global model (a get on ducf/cloud/round gets the open round)."""
        return encode(self.global_message(max(self.next_round - 1, 0)))

    # ------------------------------------------------------------------ rounds
    def run(self) -> None:
        s, fed = self.bus, self.cfg.federation
        handles = [
            s.subscribe(keys.cloud_update_all(), self.on_update),
            s.watch(keys.alive_role(keys.ROLE_ET), self.on_alive),
            s.serve(keys.cloud_model(), lambda _params: self.newest_model()),
            s.serve(keys.CLOUD_ROUND, lambda _params: self._round_payload),
        ]
        token = s.declare_token(keys.alive(keys.ROLE_CA, "cloud"))
        event(log, "aggregator_started", strategy=self.strategy.name, rounds=fed.rounds, run_id=self.run_id,
              resume_round=self.next_round, resumed_from_checkpoint=self.resumed_from)
        if self.resumed_from is not None:  # it may have been saved but not yet published when we stopped
            s.put(keys.cloud_model(), encode(self.global_message(self.resumed_from)))
        try:
            need = max(fed.expected_trainers, fed.quorum)
            if self.next_round < fed.rounds and not wait_until(lambda: len(self.alive_trainers) >= need, 1e9, self.stop):
                return
            retries = 0
            while self.next_round < fed.rounds and not self.stop:
                if self.run_round(self.next_round):
                    self.next_round += 1
                    retries = 0
                elif not self.stop:
                    retries += 1
                    if retries > fed.max_round_retries:
                        raise QuorumError(f"round {self.next_round} missed its quorum of {fed.quorum} {retries} times")
            if fed.linger and not self.stop:
                event(log, "lingering", rounds_done=self.next_round, version=self.version)
                while not self.stop.wait(0.5):
                    pass
        finally:
            token.undeclare()
            for h in handles:
                h.undeclare()

    def run_round(self, r: int) -> bool:
        fed = self.cfg.federation
        with self._lock:
            self.results, self.open_round = {}, r
            expected = self.expected = set(self.alive_trainers)
        msg = self.signer.sign(RoundStart(run_id=self.run_id, round=r, weights=weights_to_wire(self.arrays),
                                          deadline_s=fed.round_deadline_s, strategy=self.strategy.name, global_version=self.version,
                                          state_features=self.cfg.state.features))
        self._round_payload = encode(msg)
        self.bus.put(keys.CLOUD_ROUND, self._round_payload)
        event(log, "round_started", round=r, trainers=sorted(expected), deadline_s=fed.round_deadline_s)
        started, started_at = time.monotonic(), time.time()
        all_in = lambda: expected <= set(self.results) and len(self.results) >= fed.quorum  # noqa: E731
        wait_until(all_in, fed.round_deadline_s, self.stop)
        with self._lock:
            results, self.open_round = list(self.results.values()), None
        if self.stop:
            return False
        if len(results) < fed.quorum:
            event(log, "quorum_missed", logging.WARNING, round=r, updates=len(results), quorum=fed.quorum)
            return False
        outcome = self.strategy.aggregate_fit(self.arrays, results, fed.server_lr)
        self.arrays = outcome.arrays
        self.version += 1
        save_checkpoint(fed.checkpoint_dir, Checkpoint(round=r, arrays=self.arrays, strategy=self.strategy.name,
                                                       version=self.version, extra={"run_id": self.run_id}))
        self.bus.put(keys.cloud_model(), encode(self.global_message(r)))
        record = {"round": r, "version": self.version, "updates": len(results),
                  "intersections": [x.intersection for x in results], "gammas": list(outcome.gammas),
                  "train_loss": {x.intersection: x.train_loss for x in results},
                  "update_norms": {x: round(n, 4) for x, n in outcome.update_norms.items()}, "clipped": list(outcome.clipped),
                  "started_at": round(started_at, 3), "seconds": round(time.monotonic() - started, 3), "refused_updates": self.refused_updates()}
        self.history.append(record)
        metrics.observe_round(record["seconds"])
        event(log, "round_aggregated", **record)
        return True

    def refused_updates(self) -> int:
        return sum(n for label, n in self.rejects.snapshot().items() if label.startswith("local_update:"))

    def global_message(self, r: int) -> GlobalModel:
        return self.signer.sign(GlobalModel(run_id=self.run_id, round=r, version=self.version, weights=weights_to_wire(self.arrays),
                                            strategy=self.strategy.name, state_features=self.cfg.state.features))

    def stats(self) -> dict:
        return {"role": keys.ROLE_CA, "strategy": self.strategy.name, "next_round": self.next_round,
                "version": self.version, "resumed_from": self.resumed_from, "run_id": self.run_id,
                "rounds": self.history, "rejected": self.rejects.snapshot()}
