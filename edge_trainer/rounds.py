"""The edge trainer's round protocol as a pure core: a decoded message or an event in, decisions out.

It decides which aggregator run the trainer is in and how it joins one, which pushed rounds it takes,
when it redoes its last round or sends its last update again, and when it adopts a global model
(docs/DESIGN-CHOICES.md, "Round protocol" and "WAN faults"). The daemon (edge_trainer/daemon.py) is
the adapter: it decodes and validates every message, calls these methods under one lock, and carries
the decisions out (loads weights, puts on the bus, logs, persists). Nothing here touches a bus, a store,
a clock or torch, so each rule is tested by calling methods (tests/unit/test_trainer_rounds.py).

Who calls what: the bus's threads hand in rounds (:meth:`RoundProtocol.on_round`), global models
(:meth:`~RoundProtocol.on_global`) and the aggregator's liveliness (:meth:`~RoundProtocol.on_aggregator`);
the training loop asks whether to look the run up (:meth:`~RoundProtocol.take_lookup`), takes the
pending round (:meth:`~RoundProtocol.start_pending_round`) or global model
(:meth:`~RoundProtocol.take_global`), and reports the round it finished
(:meth:`~RoundProtocol.round_finished`).
"""

from __future__ import annotations

from collections.abc import Callable, Mapping
from dataclasses import dataclass
from typing import Any

from common.messages import GlobalModel, RoundStart

Arrays = Mapping[str, Any]  # a model's weights by parameter name, already checked against the policy's shapes
RUN_ID_LEN = 16
MAX_COUNT = 2**40


def is_count(value: Any) -> bool:
    """A counter read back from the store's meta: an int in [0, MAX_COUNT] (a bool or a float is not one)."""
    return type(value) is int and 0 <= value <= MAX_COUNT


# ------------------------------------------------------------------ decisions
@dataclass(frozen=True, slots=True)
class Refuse:
    """Refuse a message and count it under ``kind:reason`` (the daemon's RejectCounter)."""

    kind: str
    reason: str
    detail: str


@dataclass(frozen=True, slots=True)
class RunJoined:
    """The trainer is now in ``run_id`` (its rounds count from scratch): log it and persist."""

    run_id: str
    previous_run: str | None
    round: int


@dataclass(frozen=True, slots=True)
class Resend:
    """Put the last LocalUpdate again: it was sent for ``round``, which the aggregator still waits for."""

    payload: bytes
    round: int


@dataclass(frozen=True, slots=True)
class CloudChanged:
    """The aggregator's liveliness token appeared (``reachable``) or vanished: worth a log line."""

    reachable: bool
    last_round: int
    in_round: bool


@dataclass(frozen=True, slots=True)
class StartRound:
    """Train round ``msg.round`` from its weights (the global model of version ``msg.global_version``)."""

    msg: RoundStart
    arrays: Arrays


@dataclass(frozen=True, slots=True)
class AdoptGlobal:
    """Take the global model ``msg`` (version ``msg.version``) as the weights the vehicles drive."""

    msg: GlobalModel
    arrays: Arrays


Action = Refuse | RunJoined | Resend | CloudChanged


# ------------------------------------------------------------------ what survives a restart
@dataclass(frozen=True, slots=True)
class RunPosition:
    """Where the trainer stands in its run: the part of the protocol's state kept in the store's meta."""

    run_id: str | None = None
    last_round: int = -1  # the last round it finished and sent an update for (-1: none in this run)
    global_version: int = 0  # of the global model its weights start from

    @classmethod
    def read(cls, get_meta: Callable[[str, Any, Callable[[Any], bool]], Any]) -> RunPosition:
        """From ``ExperienceStore.get_meta`` (a value that fails its check is quarantined there and the
        default used); the keys are the ones the daemon always wrote, so an existing store resumes."""
        return cls(run_id=get_meta("run_id", None, lambda v: v is None or (isinstance(v, str) and len(v) == RUN_ID_LEN)),
                   last_round=get_meta("last_round", -1, lambda v: type(v) is int and -1 <= v <= MAX_COUNT),
                   global_version=get_meta("global_version", 0, is_count))

    def meta(self) -> dict[str, Any]:
        """The meta entries :meth:`read` reads back."""
        return {"run_id": self.run_id, "last_round": self.last_round, "global_version": self.global_version}


# ------------------------------------------------------------------ the core
class RoundProtocol:
    """The trainer's run and rounds. Not thread-safe: the caller serializes every call."""

    def __init__(self, max_round_step: int, position: RunPosition = RunPosition(), lookup_every_s: float = 1.0) -> None:
        self.max_round_step = max_round_step  # limits.max_round_step: how far past the newest round a push may go
        self.lookup_every_s = lookup_every_s
        self.run_id, self.last_round, self.global_version = position.run_id, position.last_round, position.global_version
        self.round: RoundStart | None = None  # the round being trained
        self.pending_round: StartRound | None = None  # taken, to start at the training loop's next look
        self.pending_global: AdoptGlobal | None = None  # taken, to adopt once no round is in progress
        self.in_run = False  # since this process started, a round or global model of our run was accepted
        self.cloud_reachable = False  # the aggregator's liveliness token is seen
        self.lookup_due = True  # ask the aggregator for its open round: at start, on another run's message, when it appears
        self.resend_due = False  # the cloud came back: resend the last update if its round is still the open one
        self.last_update: bytes | None = None  # the last LocalUpdate sent, for round last_round of this run only
        self._last_lookup = -float("inf")

    @property
    def position(self) -> RunPosition:
        return RunPosition(self.run_id, self.last_round, self.global_version)

    def newest_round(self) -> int:
        """The newest round finished, in progress or pending: a round joined by lookup (after a cut, say)
        counts before it is finished, so the rounds pushed after it are in step ("WAN faults")."""
        return max(self.last_round, -1 if self.round is None else self.round.round,
                   -1 if self.pending_round is None else self.pending_round.msg.round)

    def cut_off_and_idle(self) -> bool:
        """In a run, the aggregator out of sight and no round to train: the site may drive on untrained."""
        return not self.cloud_reachable and self.run_id is not None and self.round is None and self.pending_round is None

    # -------------------------------------------------------------- inputs (the bus's threads)
    def on_round(self, msg: RoundStart, arrays: Arrays, looked_up: bool = False) -> tuple[Action, ...]:
        """A RoundStart, pushed or (``looked_up``) the aggregator's reply to :meth:`take_lookup`'s query.

        A pushed round must be of our run and lie in [last round, newest round + max_round_step], so a
        forged round 10⁹ cannot end a run; a pushed round of another run makes us ask the aggregator, and
        that reply is the one way to join a run. A re-pushed last round is redone (the aggregator re-runs
        a round it lost); a looked-up copy of it only says the aggregator still waits, which after a cut
        means our update may have been lost: it is sent again, once per return of the cloud.
        """
        if not looked_up and msg.run_id != self.run_id:
            self.lookup_due = True
            if self.run_id is None:
                return ()  # not in any run yet: the lookup will join the aggregator's
            return (Refuse("round_start", "other_run", f"round={msg.round}"),)
        if not looked_up and not self.last_round <= msg.round <= self.newest_round() + self.max_round_step:
            return (Refuse("round_start", "round_out_of_step", f"round={msg.round}"),)
        actions: list[Action] = []
        if msg.run_id != self.run_id:  # looked up: joining a run, whose rounds count from scratch
            actions.append(RunJoined(msg.run_id, self.run_id, msg.round))
            self.run_id, self.last_round, self.round, self.last_update = msg.run_id, -1, None, None
        if self._is_new(msg.round, redo_last=not looked_up):
            self.pending_round = StartRound(msg, arrays)
        elif looked_up and self.resend_due and self.round is None and msg.round == self.last_round and self.last_update is not None:
            actions.append(Resend(self.last_update, msg.round))
        self.in_run = True
        if looked_up:
            self.resend_due = False
        return tuple(actions)

    def _is_new(self, r: int, redo_last: bool) -> bool:
        if self.round is not None:
            return r > self.round.round
        return r > self.last_round or (redo_last and r == self.last_round)

    def on_global(self, msg: GlobalModel, arrays: Arrays) -> tuple[Action, ...]:
        """A round's global model: kept for adoption if it is of our run, in step and newer than ours and
        than the one already kept.

        A replay of an older version is refused (versions only grow within a run); the same version is
        accepted silently (the RoundStart after it carried it already)."""
        detail = f"round={msg.round} version={msg.version}"
        if msg.run_id != self.run_id:
            self.lookup_due = True  # the reply to our lookup decides which run we are in
            if self.run_id is None:
                return ()  # not in any run yet (just started): nothing to refuse
            return (Refuse("global_model", "other_run", detail),)
        if not msg.round <= self.newest_round() + self.max_round_step:
            return (Refuse("global_model", "round_out_of_step", detail),)
        if msg.version < self.global_version:
            return (Refuse("global_model", "older_version", detail),)
        self.in_run = True  # the aggregator's run is ours (after its last round, its model says so)
        if msg.version > max(self.global_version, self.pending_global.msg.version if self.pending_global else -1):
            self.pending_global = AdoptGlobal(msg, arrays)  # a late older one must not displace a newer one kept
        return ()

    def on_aggregator(self, reachable: bool) -> tuple[Action, ...]:
        """The aggregator's liveliness token appeared or vanished: look the run up when it appears, and
        after a cut, be ready to resend the update that may have been lost."""
        if reachable:
            self.lookup_due = True
            if not self.cloud_reachable:
                self.resend_due = True
        changed = reachable != self.cloud_reachable
        self.cloud_reachable = reachable
        return (CloudChanged(reachable, self.last_round, self.round is not None),) if changed else ()

    # -------------------------------------------------------------- the training loop
    def take_lookup(self, now: float) -> bool:
        """Whether to query the aggregator's open round now: when due, at most once per ``lookup_every_s``
        (``now`` on a monotonic clock), whatever arrives."""
        if not self.lookup_due or now - self._last_lookup < self.lookup_every_s:
            return False
        self.lookup_due, self._last_lookup = False, now
        return True

    def start_pending_round(self) -> StartRound | None:
        """The pending round becomes the round in progress (one in progress is abandoned), its weights the
        global model the trainer starts from."""
        start, self.pending_round = self.pending_round, None
        if start is not None:
            self.round, self.global_version = start.msg, start.msg.global_version
        return start

    def take_global(self) -> AdoptGlobal | None:
        """The pending global model, once no round is in progress (a round trains from its own start;
        the newest global comes with the next), if it is still newer than ours."""
        if self.round is not None or self.pending_global is None:
            return None
        adopt, self.pending_global = self.pending_global, None
        if adopt.msg.version <= self.global_version:
            return None
        self.global_version = adopt.msg.version
        return adopt

    def round_finished(self, finished: RoundStart, update: bytes) -> None:
        """``finished`` is trained and its LocalUpdate ``update`` sent. Ignored if the trainer joined
        another run while it trained (that run's rounds are not this one's)."""
        if self.round is finished:
            self.last_round, self.round, self.last_update = finished.round, None, update
