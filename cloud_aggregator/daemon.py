"""The cloud aggregator daemon: the thin adapter between the bus and the round protocol.

The rules — when a round starts and closes, which updates count, what a round's record holds — live in
the pure core, cloud_aggregator/rounds.py (docs/ARCHITECTURE.md, "Protocol cores — aggregator"). This
module does what the core must not: it reads the run id and the newest usable checkpoint from
``federation.checkpoint_dir``, wires the core to the bus (updates, trainers' liveliness, the model and
round queryables, the aggregator's own token), asks it every :data:`TICK_S` whether a round closes or
starts, and carries out the actions it returns in their order: puts, checkpoint writes, metrics and event
lines. Bus callbacks run on the bus's threads, so every call into the core holds one lock; actions run
outside it, so a blocking put or an fsync never holds up an arriving update.

Rounds belong to one *run*: an id chosen at the aggregator's first start, kept in its checkpoint
directory (``run_id``) and on every RoundStart, LocalUpdate and GlobalModel, so a resumed aggregator
continues its run at the round after its last checkpoint (docs/DESIGN-CHOICES.md, "Round protocol").
"""

from __future__ import annotations

import logging
import os
import secrets
import threading
import time
from pathlib import Path

from common import keys, metrics
from common.bus import Bus, Handle, Message
from common.codec import RejectCounter
from common.config import DUCFConfig
from common.policy import expected_shapes
from common.runtime import StopFlag, event
from common.signing import Signer
from common.validation import Bounds
from common.wire_limits import limits_from_config
from cloud_aggregator import RUN_ID_FILE, read_run_id
from cloud_aggregator.checkpoint import load_latest_checkpoint, save_checkpoint
from cloud_aggregator.rounds import Action, AggregatorCore, Event, Put, QuorumError, RoundAggregated, SaveCheckpoint

__all__ = ["TICK_S", "CloudAggregator", "QuorumError", "load_or_create_run_id"]

log = logging.getLogger("ducf.aggregator")
TICK_S = 0.02  # how often the core is asked to close or start a round: a round closes at most this late after its last update
LINGER_POLL_S = 0.5


def load_or_create_run_id(directory: str | Path) -> str:
    """The run id kept in ``directory/run_id``; a new random one (written atomically) when there is none
    or it is unreadable, so a restart before the first checkpoint still continues the same run."""
    path = Path(directory) / RUN_ID_FILE
    run_id = read_run_id(directory)
    if run_id is not None:
        return run_id
    if path.exists():
        log.warning("run id file %s is unusable; starting a new run", path)
    run_id = secrets.token_hex(8)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(f".run_id.{os.getpid()}.tmp")
    tmp.write_text(run_id + "\n")
    os.replace(tmp, path)
    return run_id


class CloudAggregator:
    """Runs :class:`~cloud_aggregator.rounds.AggregatorCore` on a bus until its rounds are done (then lingers
    when ``federation.linger``), the stop flag is set, or the core gives up (:class:`QuorumError`)."""

    def __init__(self, cfg: DUCFConfig, bus: Bus, stop: StopFlag):
        self.cfg, self.bus, self.stop = cfg, bus, stop
        fed = cfg.federation
        self.rejects = RejectCounter(log, limits_from_config(cfg))
        run_id = load_or_create_run_id(fed.checkpoint_dir)
        checkpoint = load_latest_checkpoint(
            fed.checkpoint_dir, expected_shapes(cfg.learning.hidden), Bounds.from_config(cfg).max_weight_abs,
            on_quarantine=lambda path, why: self.rejects.refuse("checkpoint", "quarantined", why))
        self.core = AggregatorCore(cfg, run_id, checkpoint=checkpoint, signer=Signer.from_config(cfg), rejects=self.rejects)
        self._lock = threading.Lock()

    # ------------------------------------------------------------------ bus callbacks (any thread)
    def on_update(self, message: Message) -> None:
        with self._lock:
            actions = self.core.on_update(message.key, message.payload)
        self.carry_out(actions)

    def on_alive(self, key: str, up: bool) -> None:
        with self._lock:
            self.core.on_alive(key, up)

    def answer_model(self, _params: dict[str, str]) -> bytes:
        with self._lock:
            return self.core.answer_model()

    def answer_round(self, _params: dict[str, str]) -> bytes | None:
        with self._lock:
            return self.core.answer_round()

    # ------------------------------------------------------------------ the loop
    def declare(self) -> list[Handle]:
        """Everything the aggregator declares on its bus, its liveliness token last (undeclare in reverse)."""
        s = self.bus
        return [
            s.subscribe(keys.cloud_update_all(), self.on_update),
            s.watch(keys.alive_role(keys.ROLE_ET), self.on_alive),
            s.serve(keys.cloud_model(), self.answer_model),
            s.serve(keys.CLOUD_ROUND, self.answer_round),
            s.declare_token(keys.alive(keys.ROLE_CA, "cloud")),
        ]

    def run(self) -> None:
        handles = self.declare()
        try:
            with self._lock:
                actions = self.core.startup()
            self.carry_out(actions)
            while not self.stop:
                with self._lock:
                    actions, finished = self.core.tick(time.monotonic(), time.time()), self.core.finished
                self.carry_out(actions)
                if finished or self.stop.wait(TICK_S):
                    break
            if self.cfg.federation.linger and not self.stop:
                event(log, "lingering", rounds_done=self.core.next_round, version=self.core.version)
                while not self.stop.wait(LINGER_POLL_S):
                    pass
        finally:
            for h in reversed(handles):
                h.undeclare()

    def carry_out(self, actions: list[Action]) -> None:
        """Do what the core asked, in its order (the checkpoint is on disk before the model that announces it)."""
        for action in actions:
            match action:
                case Put(key, payload):
                    self.bus.put(key, payload)
                case SaveCheckpoint(checkpoint):
                    save_checkpoint(self.cfg.federation.checkpoint_dir, checkpoint)
                case Event(name, fields, level):
                    event(log, name, level, **fields)
                case RoundAggregated(record):
                    metrics.observe_round(record["seconds"])
                    event(log, "round_aggregated", **record)
                case _:
                    raise TypeError(f"unknown aggregator action {action!r}")

    def stats(self) -> dict:
        with self._lock:
            c = self.core
            return {"role": keys.ROLE_CA, "strategy": c.strategy.name, "next_round": c.next_round,
                    "version": c.version, "resumed_from": c.resumed_from, "run_id": c.run_id,
                    "rounds": list(c.history), "rejected": self.rejects.snapshot()}
