"""The federation's protocol under any interleaving: a hypothesis state machine over all three tiers.

The daemons are the real adapters (:class:`CloudAggregator`, :class:`EdgeTrainer`,
:class:`VehicleInteractor`) around their protocol cores, each declared on one queueing
:class:`common.bus.InMemoryNetwork`, signed as a secured deployment is (``ducf keys init``). Nothing
moves unless a rule moves it: a put waits in ``pending`` until a rule delivers it (in any order), drops
it, duplicates it or forges a copy (bytes flipped, a field changed under the old signature, the
signature stripped, an old message replayed, an update for the open round or an edge model in a site's
name that its trainer never sent); time moves only when a rule ticks the aggregator; a tier restarts
from what it persisted (the aggregator in the middle of closing a round, too). After every step:

* rounds only move forward within the run: the checkpoints written are rounds 0, 1, 2, … each once,
  and the global version counts them;
* at most one update per trainer per round, and every update the aggregator holds is one an honest
  trainer sent for that round (no forgery, no replay of another round);
* a trainer's last finished round never goes back within its run, and no trainer or vehicle holds a
  global model newer than the aggregator's (nothing forged is obeyed);
* model versions on the road only grow (per vehicle process: (global version, edge version));
* a restarted tier resumes from what it persisted (the trainer's run position, the aggregator's round,
  version and run id as of its last checkpoint).

And at the end, with the chaos over and the messages delivered, every round completes.

Each of these was seen to catch a broken rule (the aggregator taking an update of another round, or
one with a bad signature; a vehicle driving an unsigned edge model): run with
``--hypothesis-show-statistics`` to see how far the runs get (rounds checkpointed, refusals by reason).
"""

from __future__ import annotations

import logging
import shutil
import tempfile
from pathlib import Path

import numpy as np
from hypothesis import HealthCheck, event, settings
from hypothesis import strategies as st
from hypothesis.stateful import RuleBasedStateMachine, initialize, invariant, precondition, rule

from cloud_aggregator.daemon import CloudAggregator
from cloud_aggregator.rounds import SaveCheckpoint
from common import keys
from common.bus import Envelope, InMemoryNetwork
from common.codec import decode, encode, wire_to_arrays
from common.config import load_config
from common.messages import EdgeModel, GlobalModel, LocalUpdate, RoundStart
from common.runtime import StopFlag
from common.signing import init_key_set
from edge_trainer.daemon import EdgeTrainer
from vehicle_interactor.daemon import VehicleInteractor

SITES = {"A": 600.0, "B": 1800.0}
ROUNDS = 8
DEADLINE_S = 10.0
EXAMPLES = 100
STEPS = 40
_KEYS = Path(tempfile.mkdtemp(prefix="ducf-sm-keys-"))
init_key_set(_KEYS, list(SITES))


def config(tmp: Path, identity: str | None):
    sets = {"federation.rounds": ROUNDS, "federation.quorum": 1, "federation.expected_trainers": len(SITES),
            "federation.round_deadline_s": DEADLINE_S, "federation.max_round_retries": 10_000,
            "federation.checkpoint_dir": str(tmp / "aggregator"), "store.path": str(tmp / "experience"),
            "learning.hidden": 8, "security.trusted_keys": str(_KEYS / "public.json")}
    if identity is not None:
        sets["security.signing_key"] = str(_KEYS / f"{identity}.key")
    return load_config(overrides=sets)


KINDS = ["round_start", "global_model", "local_update", "edge_model"]
MESSAGE_OF = {"round_start": RoundStart, "global_model": GlobalModel, "local_update": LocalUpdate, "edge_model": EdgeModel}


def kind_of(key: str) -> str | None:
    if key == keys.CLOUD_ROUND:
        return "round_start"
    if key == keys.cloud_model():
        return "global_model"
    if key.startswith("ducf/cloud/update/"):
        return "local_update"
    if key.startswith("ducf/edge/") and key.endswith("/model"):
        return "edge_model"
    return None


class RecordingNetwork(InMemoryNetwork):
    """A queueing network that keeps every put a tier made (forgeries are added to ``pending`` directly),
    the updates and edge models among them also decoded, once."""

    def __init__(self):
        super().__init__(deliver="queue")
        self.sent: list[Envelope] = []
        self.decoded: dict[str, list] = {"local_update": [], "edge_model": []}

    def put(self, sender: str, key: str, payload: bytes) -> None:
        super().put(sender, key, payload)
        self.sent.append(self.pending[-1])
        kind = kind_of(key)
        if kind in self.decoded:
            self.decoded[kind].append(decode(payload, MESSAGE_OF[kind]))


def lineage_position(vehicle: VehicleInteractor) -> tuple[int, int]:
    return vehicle.global_version, vehicle.model_version if vehicle.model_source == "edge" else 0


class Federation(RuleBasedStateMachine):
    def __init__(self):
        super().__init__()
        logging.getLogger("ducf").setLevel(logging.WARNING)  # one line per event would be most of the run time
        self.tmp = Path(tempfile.mkdtemp(prefix="ducf-sm-"))
        self.network = RecordingNetwork()
        self.now = 0.0
        self.forged = 0
        self.checkpointed: list[tuple[int, int]] = []  # (round, version) of every checkpoint written, all processes
        self.last_rounds: dict[str, tuple[str | None, int]] = {}
        self.road: dict[str, tuple[int, int]] = {}
        self.start_aggregator()
        self.trainers: dict[str, EdgeTrainer] = {}
        self.vehicles: dict[str, VehicleInteractor] = {}
        for x in SITES:
            self.start_trainer(x)
            self.start_vehicle(x)

    # ------------------------------------------------------------------ the tiers
    def start_aggregator(self) -> None:
        self.aggregator = CloudAggregator(config(self.tmp, "aggregator"), self.network.bus("aggregator"), StopFlag(install=False))
        take_update = self.aggregator.on_update

        def on_update_then_check(message):  # an update taken is checked at once: its round may close in the same step
            take_update(message)
            self.the_aggregator_holds_only_honest_updates_of_the_open_round()

        self.aggregator.on_update = on_update_then_check
        self.aggregator.declare()
        self.carry_out(self.aggregator.core.startup())

    def start_trainer(self, x: str, persisted=None) -> None:
        trainer = EdgeTrainer(config(self.tmp, f"trainer-{x}"), self.network.bus(f"trainer-{x}"), x, SITES[x], StopFlag(install=False))
        if persisted is not None:  # a restart: before it hears anything, it stands where it stood
            assert trainer.rounds.position == persisted, (x, persisted, trainer.rounds.position)
        trainer.rounds.lookup_every_s = 0.0  # the machine decides when time passes; a lookup is a rule's step
        trainer.declare()
        trainer.start()
        self.trainers[x] = trainer

    def start_vehicle(self, x: str) -> None:
        vehicle = VehicleInteractor(config(self.tmp, None), self.network.bus(f"vehicle-{x}"), x, SITES[x], StopFlag(install=False))
        vehicle.declare()
        vehicle.start()
        self.vehicles[x] = vehicle
        self.road[x] = lineage_position(vehicle)

    def carry_out(self, actions) -> None:
        for action in actions:
            if isinstance(action, SaveCheckpoint):
                self.checkpointed.append((action.checkpoint.round, action.checkpoint.version))
        self.aggregator.carry_out(actions)

    def pick(self, i: int) -> int:
        return i % len(self.network.pending)

    @initialize(rounds=st.integers(0, 3))
    def some_rounds_first(self, rounds):
        """Start from a run some rounds in, so there are updates and models to replay and forge from the first step."""
        self.honest_work(rounds) if rounds else None

    # ------------------------------------------------------------------ the network
    @precondition(lambda self: self.network.pending)
    @rule(i=st.integers(0, 10**6))
    def deliver(self, i):
        self.network.deliver(self.network.pending.pop(self.pick(i)))

    @precondition(lambda self: self.network.pending)
    @rule(i=st.integers(0, 10**6))
    def drop(self, i):
        self.network.pending.pop(self.pick(i))

    @precondition(lambda self: self.network.pending)
    @rule(i=st.integers(0, 10**6))
    def duplicate(self, i):
        j = self.pick(i)
        self.network.pending.insert(j, self.network.pending[j])

    def sent_of(self, kind: str, i: int) -> Envelope | None:
        """The ``i``-th newest honest message of ``kind`` sent so far (mod their number), or None: the newest
        ones are the forger's best material, the open round's own."""
        pool = [e for e in self.network.sent if kind_of(e.key) == kind]
        return pool[-1 - i % len(pool)] if pool else None

    @rule(kind=st.sampled_from(KINDS), i=st.integers(0, 5))
    def replay(self, kind, i):
        old = self.sent_of(kind, i)
        if old is not None:
            self.network.pending.append(Envelope("forger", old.key, old.payload))
            self.forged += 1

    @rule(kind=st.sampled_from(KINDS), i=st.integers(0, 5), at=st.integers(0, 10**6), byte=st.integers(1, 255))
    def flip_bytes(self, kind, i, at, byte):
        old = self.sent_of(kind, i)
        if old is not None:
            data = bytearray(old.payload)
            data[at % len(data)] ^= byte
            self.network.pending.append(Envelope("forger", old.key, bytes(data)))
            self.forged += 1

    @rule(kind=st.sampled_from(KINDS), i=st.integers(0, 5),
          change=st.sampled_from(["round+1", "version+5", "other_site", "unsigned", "other_run"]))
    def alter_a_field(self, kind, i, change):
        """A well-formed message whose fields were changed after it was signed (or whose signature was removed)."""
        old = self.sent_of(kind, i)
        if old is None:
            return
        msg, key = decode(old.payload, MESSAGE_OF[kind]), old.key
        fields = type(msg).model_fields
        if change == "round+1" and "round" in fields:
            msg = msg.model_copy(update={"round": msg.round + 1})
        elif change == "version+5" and "version" in fields:
            msg = msg.model_copy(update={"version": msg.version + 5})
        elif change == "other_site" and "intersection" in fields:
            other = next(x for x in SITES if x != msg.intersection)
            msg = msg.model_copy(update={"intersection": other})
            key = keys.cloud_update(other) if kind == "local_update" else keys.edge_model(other)
        elif change == "unsigned":
            msg = msg.model_copy(update={"signer": None, "signature": None})
        elif change == "other_run" and "run_id" in fields:
            msg = msg.model_copy(update={"run_id": "f" * 16})
        self.network.pending.append(Envelope("forger", key, encode(msg)))
        self.forged += 1

    @rule(x=st.sampled_from(sorted(SITES)),
          how=st.sampled_from(["older_round", "other_site", "round_changed", "unsigned", "other_run"]))
    def attack_the_open_round(self, x, how):
        """An update for the open round in ``x``'s name that ``x`` did not send, delivered at once: an older
        round's replayed, the other site's re-keyed, a round number changed under the old signature, the
        signature stripped, another run's."""
        open_round = self.aggregator.core.open_round
        updates = self.network.decoded["local_update"]
        if open_round is None or not updates:
            return
        mine = [u for u in updates if u.intersection == x]
        theirs = [u for u in updates if u.intersection != x]
        older = [u for u in mine if u.round < open_round.number]
        if how == "older_round" and older:
            msg = older[-1]
        elif how == "other_site" and theirs:
            msg = theirs[-1].model_copy(update={"intersection": x, "round": open_round.number})
        elif how in ("round_changed", "unsigned") and mine:
            msg = mine[-1].model_copy(update={"round": open_round.number})
            if how == "unsigned":
                msg = msg.model_copy(update={"signer": None, "signature": None})
        elif how == "other_run" and mine:
            msg = mine[-1].model_copy(update={"round": open_round.number, "run_id": "f" * 16})
        else:
            return
        self.forged += 1
        self.network.deliver(Envelope("forger", keys.cloud_update(x), encode(msg)))

    @rule(x=st.sampled_from(sorted(SITES)), how=st.sampled_from(["other_site", "version_changed", "unsigned"]))
    def attack_the_road(self, x, how):
        """An edge model for ``x``'s vehicles that ``x``'s trainer did not publish, delivered at once."""
        models = self.network.decoded["edge_model"]
        mine = [m for m in models if m.intersection == x]
        theirs = [m for m in models if m.intersection != x]
        if how == "other_site" and theirs:
            msg = theirs[-1].model_copy(update={"intersection": x})
        elif how in ("version_changed", "unsigned") and mine:
            msg = mine[-1].model_copy(update={"version": mine[-1].version + 5})
            if how == "unsigned":
                msg = msg.model_copy(update={"signer": None, "signature": None})
        else:
            return
        self.forged += 1
        self.network.deliver(Envelope("forger", keys.edge_model(x), encode(msg)))

    # ------------------------------------------------------------------ time and the tiers' own steps
    @rule(dt=st.sampled_from([0.05, 1.0, DEADLINE_S]))
    def tick(self, dt):
        self.now += dt
        self.carry_out(self.aggregator.core.tick(self.now))

    @rule(x=st.sampled_from(sorted(SITES)))
    def trainer_steps(self, x):
        """What the trainer's loop does between training chunks: look the run up, start a pending round,
        adopt a pending global model."""
        trainer = self.trainers[x]
        trainer.look_up_run(timeout_s=0.0)
        trainer.maybe_start_round()
        trainer.maybe_adopt_global()

    @rule(x=st.sampled_from(sorted(SITES)))
    def trainer_finishes_its_round(self, x):
        """Its local steps are done: the update goes out. A gradient step would cost a torch call; a nudge of
        the weights particular to the site and round stands in for it, so every honest update differs."""
        trainer = self.trainers[x]
        r = trainer.rounds.round
        if r is not None:
            nudge = 1e-3 * (1 + sorted(SITES).index(x) + 10 * r.round)
            trainer.learner.load_arrays({n: w + nudge for n, w in trainer.learner.arrays().items()})
            trainer.finish_round(r)

    @rule(cycles=st.integers(1, 3))
    def honest_work(self, cycles=1):
        """A stretch of honest traffic, so that runs reach the later rounds where replays and restarts have
        something to break: per cycle, what is pending is delivered and time passes a little (closing the
        round the updates complete, opening the next), then both trainers take it up and finish it. The
        updates are left pending: the next steps may forge from them, reorder or lose them."""
        for _ in range(cycles):
            self.network.deliver_pending()
            self.tick(0.05)
            self.network.deliver_pending()
            for x in SITES:
                self.trainer_steps(x)
            self.network.deliver_pending()
            for x in SITES:
                self.trainer_finishes_its_round(x)

    # ------------------------------------------------------------------ restarts
    @rule(done=st.integers(0, 4))
    def aggregator_restarts(self, done):
        """The aggregator dies, possibly in the middle of closing a round (after ``done`` of the tick's
        actions were carried out: none, the checkpoint, the checkpoint and the model, …), and restarts."""
        actions = self.aggregator.core.tick(self.now + DEADLINE_S)
        self.carry_out(actions[:done])
        expected = self.checkpointed[-1] if self.checkpointed else (-1, 0)
        run_id = self.aggregator.core.run_id
        self.network.disconnect("aggregator")
        self.start_aggregator()
        core = self.aggregator.core
        assert (core.next_round - 1, core.version, core.run_id) == (*expected, run_id), "resumed elsewhere than its last checkpoint"

    @rule(x=st.sampled_from(sorted(SITES)))
    def trainer_restarts(self, x):
        old = self.trainers[x]
        self.network.disconnect(f"trainer-{x}")
        old.store.close()
        self.start_trainer(x, persisted=old.rounds.position)

    @rule(x=st.sampled_from(sorted(SITES)))
    def vehicle_restarts(self, x):
        self.network.disconnect(f"vehicle-{x}")
        self.start_vehicle(x)

    # ------------------------------------------------------------------ bookkeeping and invariants
    def honest_updates(self, r: int, x: str) -> list[dict]:
        """The weights of every update trainer ``x`` itself sent for round ``r``."""
        return [wire_to_arrays(u.weights) for u in self.network.decoded["local_update"] if u.intersection == x and u.round == r]

    @invariant()
    def rounds_only_move_forward_each_checkpointed_once(self):
        rounds = [r for r, _ in self.checkpointed]
        assert rounds == list(range(len(rounds))), rounds
        assert [v for _, v in self.checkpointed] == list(range(1, len(rounds) + 1)), self.checkpointed
        history = self.aggregator.core.history
        assert all(len(set(r["intersections"])) == len(r["intersections"]) for r in history), history

    @invariant()
    def the_aggregator_holds_only_honest_updates_of_the_open_round(self):
        open_round = self.aggregator.core.open_round
        if open_round is None:
            return
        for x, result in open_round.results.items():
            sent = self.honest_updates(open_round.number, x)
            assert any(all(np.array_equal(result.arrays[n], w[n]) for n in w) for w in sent), (open_round.number, x)

    @invariant()
    def trainers_never_go_back_and_obey_nothing_from_the_future(self):
        version = self.aggregator.core.version
        for x, trainer in self.trainers.items():
            run_id, last = trainer.rounds.run_id, trainer.rounds.last_round
            before_run, before_last = self.last_rounds.get(x, (None, -1))
            if run_id == before_run:
                assert last >= before_last, (x, before_last, last)
            self.last_rounds[x] = (run_id, last)
            assert trainer.rounds.global_version <= version, (x, trainer.rounds.global_version, version)

    @invariant()
    def versions_on_the_road_only_grow_and_none_is_forged(self):
        version = self.aggregator.core.version
        for x, vehicle in self.vehicles.items():
            now = lineage_position(vehicle)
            assert now >= self.road[x], (x, self.road[x], now)
            self.road[x] = now
            assert vehicle.global_version <= version, (x, vehicle.global_version, version)
            if vehicle.model_source == "edge":  # an edge model its own trainer has published
                assert vehicle.model_version <= self.trainers[x].version, (x, vehicle.model_version, self.trainers[x].version)

    def teardown(self):
        try:
            self.settle()
        finally:
            for trainer in self.trainers.values():
                trainer.store.close()
            shutil.rmtree(self.tmp, ignore_errors=True)

    def settle(self) -> None:
        """The chaos is over: deliver everything, let the trainers work and time pass; every round completes."""
        event(f"rounds checkpointed before the end: {len(self.checkpointed)}")
        event(f"forged messages: {min(self.forged, 5)}{'+' if self.forged >= 5 else ''}")
        for label in sorted(set(self.aggregator.rejects.snapshot()) | {k for t in self.trainers.values() for k in t.rejects.snapshot()}
                            | {k for v in self.vehicles.values() for k in v.rejects.snapshot()}):
            event(f"refused: {label}")
        for _ in range(20 * ROUNDS):
            if self.aggregator.core.finished:
                break
            self.honest_work()
            self.network.deliver_pending()
            self.tick(1.0)
        assert self.aggregator.core.finished, (self.aggregator.core.next_round, self.checkpointed)
        self.rounds_only_move_forward_each_checkpointed_once()


# each step is real work (signing, SQLite, numpy): generation speed is not what the health checks assume
Federation.TestCase.settings = settings(max_examples=EXAMPLES, stateful_step_count=STEPS, deadline=None,
                                        suppress_health_check=[HealthCheck.too_slow, HealthCheck.filter_too_much])
TestProtocol = Federation.TestCase
