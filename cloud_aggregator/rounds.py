"""The cloud aggregator's round protocol as a pure core: a message, a liveliness change or a tick in,
actions out.

Round r (docs/ARCHITECTURE.md, "Learning"): start it with a RoundStart carrying the global weights,
expecting the edge trainers live at that moment (cloud_aggregator/trainers.py) → take one LocalUpdate
per trainer → close it when every expected trainer has sent and the quorum is met, or at the deadline
with the quorum → aggregate (Eq. 6 as a server step, cloud_aggregator/strategies.py) → checkpoint →
publish the GlobalModel. A round closed short of its quorum is run again; after
``federation.max_round_retries`` such retries the aggregator gives up with :class:`QuorumError` (exit
code 4). The first round this process runs waits for ``max(expected_trainers, quorum)`` live trainers,
so a fleet that starts together trains together from round 0; later rounds start at once, and a round
with too few trainers runs to its deadline and counts as missed.

Updates are refused, and counted per reason, when they fail :func:`common.validation.local_update_problem`
or the signature check, when their key names another intersection (``key_mismatch``), or when they
belong to another run (``other_run``), to no open round (``round_not_open``), to an intersection
neither live nor expected (``unknown_intersection``), or repeat one already taken (``duplicate_update``:
the first update of a round counts, a replayed or forged second does not) (docs/DESIGN-CHOICES.md,
"Round protocol").

Nothing here touches the bus, the disk or a clock: time comes in as ``now`` (monotonic seconds), and what
to do comes out as :data:`Action` values, in the order to carry them out — the checkpoint is saved
before the GlobalModel that announces it is put, so a restart never resumes behind a model already
sent. cloud_aggregator/daemon.py is the adapter that carries them out.
"""

from __future__ import annotations

import logging
from dataclasses import dataclass, field
from typing import Any

from common import keys
from common.codec import RejectCounter, encode, weights_to_wire
from common.config import DUCFConfig
from common.messages import GlobalModel, LocalUpdate, RoundStart
from common.policy import expected_shapes, initial_arrays
from common.runtime import EXIT_QUORUM, GaveUp
from common.signing import Signer
from common.validation import Bounds, decode_model, local_update_problem
from common.wire_limits import limits_from_config
from cloud_aggregator.checkpoint import Checkpoint
from cloud_aggregator.strategies import FitResult, make_strategy
from cloud_aggregator.trainers import TrainerTracker

log = logging.getLogger("ducf.aggregator")


class QuorumError(GaveUp):
    """Rounds kept missing their quorum: too few edge trainers answered (exit code 4)."""

    exit_code = EXIT_QUORUM


# ------------------------------------------------------------------ actions
@dataclass(frozen=True, slots=True)
class Put:
    """Put ``payload`` on ``key`` (a RoundStart on ducf/cloud/round, a GlobalModel on ducf/cloud/model)."""

    key: str
    payload: bytes


@dataclass(frozen=True, slots=True)
class SaveCheckpoint:
    """Write ``checkpoint`` to the checkpoint directory (cloud_aggregator/checkpoint.py)."""

    checkpoint: Checkpoint


@dataclass(frozen=True, slots=True)
class Event:
    """Log the event line ``name`` with ``fields`` (common.runtime.event)."""

    name: str
    fields: dict[str, Any]
    level: int = logging.INFO


@dataclass(frozen=True, slots=True)
class RoundAggregated:
    """A round was aggregated: observe its duration and log its ``record`` (the ``round_aggregated`` line)."""

    record: dict[str, Any]


Action = Put | SaveCheckpoint | Event | RoundAggregated


# ------------------------------------------------------------------ the open round
@dataclass
class OpenRound:
    """The round in progress: who it waits for, what has arrived, when it started."""

    number: int
    expected: frozenset[str]  # the trainers live at its start
    started: float  # monotonic seconds
    started_at: float  # wall clock (time.time()), only for its record
    results: dict[str, FitResult] = field(default_factory=dict)  # by intersection, the first update of each

    def all_in(self, quorum: int) -> bool:
        """Every expected trainer has sent and the quorum is met: no reason to wait for the deadline."""
        return self.expected <= self.results.keys() and len(self.results) >= quorum

    def past_deadline(self, now: float, deadline_s: float) -> bool:
        return now - self.started >= deadline_s


# ------------------------------------------------------------------ the core
class AggregatorCore:
    """The aggregator's state — run id, next round, model version and weights, the open round, the rounds'
    records, retries — and the rules that change it. Not thread-safe: the adapter calls it under one lock.

    ``checkpoint`` is the newest usable one (None: a new run starts from the policy's initial weights);
    ``signer`` signs what it sends and checks what it receives; ``rejects`` counts every refusal.
    """

    def __init__(self, cfg: DUCFConfig, run_id: str, *, checkpoint: Checkpoint | None = None,
                 signer: Signer | None = None, rejects: RejectCounter | None = None):
        fed = cfg.federation
        self.cfg, self.run_id = cfg, run_id
        self.strategy = make_strategy(fed.strategy, trim_fraction=fed.trim_fraction, update_norm_bound=fed.update_norm_bound)
        self.bounds = Bounds.from_config(cfg)
        self.shapes = expected_shapes(cfg.learning.hidden)
        self.signer = Signer(None, None) if signer is None else signer
        self.rejects = RejectCounter(log, limits_from_config(cfg)) if rejects is None else rejects
        self.trainers = TrainerTracker(cfg.limits.max_trainers)
        if checkpoint is None:
            self.arrays, self.next_round, self.version = initial_arrays(cfg.learning.seed, cfg.learning.hidden), 0, 0
        else:
            self.arrays, self.next_round, self.version = checkpoint.arrays, checkpoint.round + 1, checkpoint.version
        self.resumed_from = None if checkpoint is None else checkpoint.round
        self.open_round: OpenRound | None = None
        self.history: list[dict[str, Any]] = []  # one record per aggregated round (stats, ducf up, the dashboard read them)
        self.retries = 0  # rounds re-run since the last aggregated one
        self.rounds_started = 0
        self._model_payload = self._encode_global()
        self._round_payload: bytes | None = None

    # -------------------------------------------------------------- inputs
    def startup(self) -> list[Action]:
        """What to do once the bus is wired: say so, and after a restart put the newest global model
        again (it may have been saved but not yet published when the last process stopped)."""
        fed = self.cfg.federation
        actions: list[Action] = [Event("aggregator_started", {
            "strategy": self.strategy.name, "rounds": fed.rounds, "run_id": self.run_id,
            "resume_round": self.next_round, "resumed_from_checkpoint": self.resumed_from})]
        if self.resumed_from is not None:
            actions.append(Put(keys.cloud_model(), self._model_payload))
        return actions

    def on_alive(self, key: str, up: bool) -> None:
        """A liveliness token appeared or vanished on ``key``."""
        refusal = self.trainers.on_alive(key, up)
        if refusal is not None:
            self.rejects.refuse("alive", refusal.reason, refusal.detail)

    def on_update(self, key: str, payload: Any) -> list[Action]:
        """A LocalUpdate put on ``key``: taken into the open round, or refused and counted."""
        try:
            sender = keys.parse_cloud_update_key(key)
        except ValueError:  # a key chunk that is not an id (ducf/cloud/update/a.b, a 60 kB name)
            self.rejects.refuse("local_update", "bad_key", key[:120])
            return []
        got = decode_model(self.rejects, payload, LocalUpdate, "local_update", self.shapes,
                           lambda m, a: "key_mismatch" if sender != m.intersection
                           else self.signer.problem(m) or local_update_problem(self.bounds, m, a))
        if got is None:
            return []
        msg, arrays = got
        problem = self._protocol_problem(msg)
        if problem is not None:
            self.rejects.refuse("local_update", problem, f"intersection={msg.intersection} round={msg.round}")
            return []
        self.open_round.results[msg.intersection] = FitResult(msg.intersection, arrays, msg.density, msg.samples, msg.train_loss)
        return [Event("update_received", {"round": msg.round, "intersection": msg.intersection, "samples": msg.samples,
                                          "train_loss": msg.train_loss})]

    def tick(self, now: float, wall: float | None = None) -> list[Action]:
        """Close the open round when it may close, and start the next one when it may start.

        ``now`` is monotonic seconds; ``wall`` the wall clock at that moment, kept as a round's
        ``started_at`` (None: ``now`` itself). A round that missed its quorum for the last allowed time is
        reported by this tick and given up on by the next, so its ``quorum_missed`` line is logged first.
        """
        fed = self.cfg.federation
        if self.retries > fed.max_round_retries:
            raise QuorumError(f"round {self.next_round} missed its quorum of {fed.quorum} {self.retries} times")
        actions: list[Action] = []
        if self.open_round is not None:
            if not (self.open_round.all_in(fed.quorum) or self.open_round.past_deadline(now, fed.round_deadline_s)):
                return actions
            actions += self._close(now)
        if self.retries <= fed.max_round_retries and self._may_start():
            actions += self._start(now, now if wall is None else wall)
        return actions

    # -------------------------------------------------------------- queries
    def answer_model(self) -> bytes:
        """What a get on ducf/cloud/model answers: the newest global model (GlobalModel, signed when configured)."""
        return self._model_payload

    def answer_round(self) -> bytes | None:
        """What a get on ducf/cloud/round answers: the newest RoundStart (None before the first), the way a
        trainer joins this run (docs/DESIGN-CHOICES.md, "Round protocol")."""
        return self._round_payload

    @property
    def finished(self) -> bool:
        """Every configured round is aggregated."""
        return self.next_round >= self.cfg.federation.rounds

    def refused_updates(self) -> int:
        return sum(n for label, n in self.rejects.snapshot().items() if label.startswith("local_update:"))

    # -------------------------------------------------------------- rules
    def _protocol_problem(self, msg: LocalUpdate) -> str | None:
        """Why a well-formed, plausible update still has no place in the open round (None: it has one)."""
        if msg.run_id != self.run_id:
            return "other_run"
        r = self.open_round
        if r is None or msg.round != r.number:
            return "round_not_open"
        if not (self.trainers.is_alive(msg.intersection) or msg.intersection in r.expected):
            return "unknown_intersection"
        if msg.intersection in r.results:
            return "duplicate_update"
        return None

    def _may_start(self) -> bool:
        if self.open_round is not None or self.finished:
            return False
        fed = self.cfg.federation
        return self.rounds_started > 0 or self.trainers.enough_alive(max(fed.expected_trainers, fed.quorum))

    def _start(self, now: float, wall: float) -> list[Action]:
        fed, r = self.cfg.federation, self.next_round
        self.open_round = OpenRound(r, self.trainers.expected_for_round(), now, wall)
        self.rounds_started += 1
        self._round_payload = encode(self.signer.sign(RoundStart(
            run_id=self.run_id, round=r, weights=weights_to_wire(self.arrays), deadline_s=fed.round_deadline_s,
            strategy=self.strategy.name, global_version=self.version, state_features=self.cfg.state.features)))
        return [Put(keys.CLOUD_ROUND, self._round_payload),
                Event("round_started", {"round": r, "trainers": sorted(self.open_round.expected), "deadline_s": fed.round_deadline_s})]

    def _close(self, now: float) -> list[Action]:
        fed, closing = self.cfg.federation, self.open_round
        self.open_round = None
        results = list(closing.results.values())
        if len(results) < fed.quorum:
            self.retries += 1
            return [Event("quorum_missed", {"round": closing.number, "updates": len(results), "quorum": fed.quorum},
                          logging.WARNING)]
        outcome = self.strategy.aggregate_fit(self.arrays, results, fed.server_lr)
        self.arrays, self.version, self.next_round, self.retries = outcome.arrays, self.version + 1, closing.number + 1, 0
        self._model_payload = self._encode_global()
        record = {"round": closing.number, "version": self.version, "updates": len(results),
                  "intersections": [x.intersection for x in results], "gammas": list(outcome.gammas),
                  "train_loss": {x.intersection: x.train_loss for x in results},
                  "update_norms": {x: round(n, 4) for x, n in outcome.update_norms.items()}, "clipped": list(outcome.clipped),
                  "started_at": round(closing.started_at, 3), "seconds": round(now - closing.started, 3),
                  "refused_updates": self.refused_updates()}
        self.history.append(record)
        checkpoint = Checkpoint(round=closing.number, arrays=self.arrays, strategy=self.strategy.name, version=self.version,
                                extra={"run_id": self.run_id})
        return [SaveCheckpoint(checkpoint), Put(keys.cloud_model(), self._model_payload), RoundAggregated(record)]

    def _encode_global(self) -> bytes:
        """The GlobalModel of the newest aggregated round (round 0's slot, version 0, before any)."""
        return encode(self.signer.sign(GlobalModel(
            run_id=self.run_id, round=max(self.next_round - 1, 0), version=self.version, weights=weights_to_wire(self.arrays),
            strategy=self.strategy.name, state_features=self.cfg.state.features)))
