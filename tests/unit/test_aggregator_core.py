"""The cloud aggregator's round protocol (cloud_aggregator/rounds.py), driven with fake time: rounds that
close when every expected trainer has sent or at their deadline, missed quorums, refusals, trainers that
die, the first round's wait, a restart from a checkpoint; and the adapter (cloud_aggregator/daemon.py)
through two rounds over an in-memory bus with fake trainers."""

from __future__ import annotations

import logging
import threading
import time

import numpy as np
import pytest

from cloud_aggregator.checkpoint import load_latest_checkpoint
from cloud_aggregator.daemon import CloudAggregator
from cloud_aggregator.rounds import AggregatorCore, Event, Put, QuorumError, RoundAggregated, SaveCheckpoint
from cloud_aggregator.trainers import Refusal, TrainerTracker
from common import keys
from common.bus import InMemoryNetwork, payload_bytes
from common.codec import decode, encode, weights_to_wire, wire_to_arrays
from common.config import load_config
from common.messages import GlobalModel, LocalUpdate, RoundStart
from common.policy import expected_shapes, initial_arrays
from common.runtime import EXIT_QUORUM, StopFlag
from common.signing import TrustedKeys, init_key_set, load_signing_key, sign

RUN = "0123456789abcdef"
DEADLINE = 10.0
DENSITY = {"A": 300.0, "B": 900.0, "C": 1500.0}


def config(tmp_path, *sets: str):
    return load_config(None, [f"store.path={tmp_path / 'store'}", f"federation.checkpoint_dir={tmp_path / 'ckpt'}",
                              f"federation.round_deadline_s={DEADLINE}", *sets])


def core_with(tmp_path, *sets: str, alive=("A", "B"), checkpoint=None) -> AggregatorCore:
    core = AggregatorCore(config(tmp_path, *sets), RUN, checkpoint=checkpoint)
    for x in alive:
        core.on_alive(keys.alive(keys.ROLE_ET, x), True)
    return core


def update(x: str, round_: int, *, seed: int = 1, run_id: str = RUN, intersection: str | None = None) -> bytes:
    return encode(LocalUpdate(run_id=run_id, round=round_, intersection=intersection or x,
                              weights=weights_to_wire(initial_arrays(seed)), density=DENSITY[x], samples=10, train_loss=0.1,
                              steps=1))


def send(core: AggregatorCore, x: str, round_: int, **kw) -> list:
    return core.on_update(keys.cloud_update(x), update(x, round_, **kw))


def kinds(actions) -> list[str]:
    """The actions as short names: ``put:<key>``, ``event:<name>``, ``checkpoint``, ``aggregated``."""
    named = {Put: lambda a: f"put:{a.key}", Event: lambda a: f"event:{a.name}", SaveCheckpoint: lambda a: "checkpoint",
             RoundAggregated: lambda a: "aggregated"}
    return [named[type(a)](a) for a in actions]


def round_start(actions) -> RoundStart:
    (put,) = [a for a in actions if isinstance(a, Put) and a.key == keys.CLOUD_ROUND]
    return decode(put.payload, RoundStart)


def test_a_round_closes_once_every_expected_trainer_has_sent_and_the_actions_come_in_order(tmp_path):
    core = core_with(tmp_path, "federation.rounds=2", "federation.expected_trainers=2")
    assert core.answer_round() is None
    started = core.tick(100.0, wall=1_700_000_000.0)
    assert kinds(started) == ["put:ducf/cloud/round", "event:round_started"]
    rs = round_start(started)
    assert (rs.run_id, rs.round, rs.global_version, rs.deadline_s) == (RUN, 0, 0, DEADLINE)
    assert started[1].fields == {"round": 0, "trainers": ["A", "B"], "deadline_s": DEADLINE}
    assert core.answer_round() == started[0].payload

    assert kinds(send(core, "A", 0)) == ["event:update_received"]
    assert core.tick(101.0) == []  # B has not sent: the round waits
    send(core, "B", 0, seed=2)
    actions = core.tick(102.5)
    # the checkpoint is written before the model that announces it is put; then the next round starts
    assert kinds(actions) == ["checkpoint", "put:ducf/cloud/model", "aggregated", "put:ducf/cloud/round", "event:round_started"]
    checkpoint, model, record = actions[0].checkpoint, decode(actions[1].payload, GlobalModel), actions[2].record
    assert (checkpoint.round, checkpoint.version, checkpoint.extra) == (0, 1, {"run_id": RUN})
    assert (model.run_id, model.round, model.version) == (RUN, 0, 1)
    np.testing.assert_array_equal(wire_to_arrays(model.weights)["fc1.weight"], checkpoint.arrays["fc1.weight"])
    assert core.answer_model() == actions[1].payload
    assert record["round"] == 0 and record["version"] == 1 and record["updates"] == 2
    assert record["intersections"] == ["A", "B"] and record["gammas"] == pytest.approx([0.25, 0.75])  # 300:900
    assert record["train_loss"] == {"A": 0.1, "B": 0.1} and set(record["update_norms"]) == {"A", "B"}
    assert record["clipped"] == [] and record["refused_updates"] == 0
    assert (record["started_at"], record["seconds"]) == (1_700_000_000.0, 2.5)
    assert round_start(actions).round == 1 and round_start(actions).global_version == 1

    send(core, "A", 1)
    send(core, "B", 1)
    last = core.tick(103.0)
    assert kinds(last) == ["checkpoint", "put:ducf/cloud/model", "aggregated"]  # round 1 was the last
    assert core.finished and core.open_round is None and [r["round"] for r in core.history] == [0, 1]
    assert core.tick(200.0) == []


def test_at_the_deadline_a_round_closes_with_its_quorum(tmp_path):
    core = core_with(tmp_path, "federation.quorum=1")
    core.tick(0.0)
    send(core, "A", 0)
    assert core.tick(DEADLINE - 0.01) == []
    actions = core.tick(DEADLINE)
    assert kinds(actions)[:3] == ["checkpoint", "put:ducf/cloud/model", "aggregated"]
    assert actions[2].record["intersections"] == ["A"] and actions[2].record["seconds"] == DEADLINE


def test_a_missed_quorum_reruns_the_round_and_gives_up_after_the_retries(tmp_path):
    core = core_with(tmp_path, "federation.quorum=2", "federation.max_round_retries=1", "federation.rounds=3")
    core.tick(0.0)
    send(core, "A", 0)
    missed = core.tick(DEADLINE)
    assert kinds(missed) == ["event:quorum_missed", "put:ducf/cloud/round", "event:round_started"]
    assert missed[0].level == logging.WARNING and missed[0].fields == {"round": 0, "updates": 1, "quorum": 2}
    assert round_start(missed).round == 0 and core.retries == 1  # the same round again, from scratch
    assert kinds(send(core, "A", 0)) == ["event:update_received"]  # A's first one counted in the missed run only
    send(core, "B", 0)
    assert "aggregated" in kinds(core.tick(DEADLINE + 1)) and core.retries == 0  # an aggregated round resets the count

    send(core, "A", 1)
    assert kinds(core.tick(2 * DEADLINE + 1)) == ["event:quorum_missed", "put:ducf/cloud/round", "event:round_started"]
    assert kinds(core.tick(3 * DEADLINE + 1)) == ["event:quorum_missed"]  # the last allowed miss: reported, no rerun
    with pytest.raises(QuorumError, match="round 1 missed its quorum of 2 2 times") as err:
        core.tick(3 * DEADLINE + 1.02)
    assert err.value.exit_code == EXIT_QUORUM == 4


def test_updates_without_a_place_in_the_open_round_are_refused_and_counted(tmp_path):
    core = core_with(tmp_path, "federation.expected_trainers=2")
    assert send(core, "A", 0) == []  # no round is open yet
    core.tick(0.0)
    assert send(core, "A", 0, run_id="fedcba9876543210") == []
    assert send(core, "A", 1) == []  # a round that is not open
    assert send(core, "C", 0) == []  # neither live nor expected
    assert core.on_update(keys.cloud_update("A"), update("B", 0)) == []  # A's key, B's update
    assert core.on_update("ducf/cloud/update/a.b", b"x") == []
    assert send(core, "A", 0) != []
    assert send(core, "A", 0, seed=5) == []  # a second one from A: the first counts
    np.testing.assert_array_equal(core.open_round.results["A"].arrays["fc1.weight"], initial_arrays(1)["fc1.weight"])
    assert core.rejects.snapshot() == {
        "local_update:round_not_open": 2, "local_update:other_run": 1, "local_update:unknown_intersection": 1,
        "local_update:key_mismatch": 1, "local_update:bad_key": 1, "local_update:duplicate_update": 1}
    send(core, "B", 0)
    assert core.tick(1.0)[2].record["refused_updates"] == 7


def test_a_trainer_that_dies_mid_round_still_counts_in_it_and_is_not_expected_in_the_next(tmp_path):
    core = core_with(tmp_path)
    core.tick(0.0)
    send(core, "A", 0)
    core.on_alive(keys.alive(keys.ROLE_ET, "B"), False)
    assert core.tick(5.0) == []  # B was expected: its update may still be on the way (or B back after a cut)
    assert kinds(send(core, "B", 0)) == ["event:update_received"]
    actions = core.tick(5.5)
    assert actions[2].record["intersections"] == ["A", "B"] and round_start(actions).round == 1
    assert core.open_round.expected == {"A"}
    assert send(core, "B", 1) == [] and core.rejects.snapshot() == {"local_update:unknown_intersection": 1}
    send(core, "A", 1)
    assert core.tick(6.0)[2].record["intersections"] == ["A"]  # closes without waiting for the dead B


def test_the_first_round_waits_for_enough_trainers_and_later_ones_do_not(tmp_path):
    core = core_with(tmp_path, "federation.expected_trainers=3", "federation.quorum=2", alive=())
    for x in ("A", "B"):
        assert core.tick(0.0) == []
        core.on_alive(keys.alive(keys.ROLE_ET, x), True)
    assert core.tick(1.0) == []  # 2 of max(expected_trainers, quorum) = 3
    core.on_alive(keys.alive(keys.ROLE_ET, "C"), True)
    assert round_start(core.tick(2.0)).round == 0 and core.open_round.expected == {"A", "B", "C"}
    for x in ("A", "B", "C"):
        send(core, x, 0)
    for x in ("B", "C"):
        core.on_alive(keys.alive(keys.ROLE_ET, x), False)
    actions = core.tick(3.0)  # round 0 aggregated; round 1 starts with one trainer live and will miss at its deadline
    assert round_start(actions).round == 1 and core.open_round.expected == {"A"}


def test_a_restart_from_the_checkpoint_continues_the_run_at_the_next_round(tmp_path):
    first = core_with(tmp_path, "federation.quorum=1")
    first.tick(0.0)
    send(first, "A", 0)
    send(first, "B", 0, seed=2)
    actions = first.tick(1.0)
    checkpoint, model_put = actions[0].checkpoint, actions[1]

    again = core_with(tmp_path, "federation.quorum=1", alive=("A",), checkpoint=checkpoint)
    assert (again.run_id, again.next_round, again.version, again.resumed_from) == (RUN, 1, 1, 0)
    started = again.startup()
    assert kinds(started) == ["event:aggregator_started", "put:ducf/cloud/model"]  # saved, maybe never published: again
    assert started[0].fields == {"strategy": "density", "rounds": 10, "run_id": RUN, "resume_round": 1,
                                 "resumed_from_checkpoint": 0}
    assert started[1] == model_put and again.answer_model() == model_put.payload
    rs = round_start(again.tick(50.0))
    assert (rs.run_id, rs.round, rs.global_version) == (RUN, 1, 1)
    np.testing.assert_array_equal(wire_to_arrays(rs.weights)["fc1.weight"], checkpoint.arrays["fc1.weight"])
    assert kinds(core_with(tmp_path / "fresh").startup()) == ["event:aggregator_started"]  # nothing to publish again


def test_the_tracker_bounds_the_trainers_and_refuses_what_it_does_not_take():
    tracker = TrainerTracker(max_trainers=2)
    assert tracker.on_alive(keys.alive(keys.ROLE_ET, "A"), True) is None
    assert tracker.on_alive(keys.alive(keys.ROLE_ET, "A"), True) is None  # the same token again: still one trainer
    assert tracker.on_alive(keys.alive(keys.ROLE_VI, "V"), True) is None  # another role: not a trainer
    assert tracker.on_alive(keys.alive(keys.ROLE_ET, "B"), True) is None
    assert tracker.on_alive(keys.alive(keys.ROLE_ET, "C"), True) == Refusal("too_many_trainers", "C")
    assert tracker.on_alive("ducf/alive/trainer/" + "t" * 100, True) == Refusal("bad_key", ("ducf/alive/trainer/" + "t" * 100)[:120])
    assert tracker.alive == tracker.expected_for_round() == {"A", "B"}
    assert tracker.enough_alive(2) and not tracker.enough_alive(3)
    tracker.on_alive(keys.alive(keys.ROLE_ET, "A"), False)
    assert tracker.alive == {"B"} and not tracker.is_alive("A")
    assert tracker.on_alive(keys.alive(keys.ROLE_ET, "C"), True) is None  # room again


# ------------------------------------------------------------------------------ the adapter on an in-memory bus

class FakeTrainer:
    """An edge trainer as the aggregator sees it: a liveliness token, and for every RoundStart a LocalUpdate
    of the round's weights moved by a fixed step (signed with its key when it has one)."""

    def __init__(self, network: InMemoryNetwork, x: str, signing_key=None):
        self.x, self.signing_key = x, signing_key
        self.bus = network.bus(f"trainer-{x}")
        self.token = self.bus.declare_token(keys.alive(keys.ROLE_ET, x))
        self.sub = self.bus.subscribe(keys.CLOUD_ROUND, self.on_round)

    def on_round(self, message) -> None:
        rs = decode(payload_bytes(message.payload), RoundStart)
        trained = {n: a + 0.01 * DENSITY[self.x] / 300 for n, a in wire_to_arrays(rs.weights, expected_shapes(64)).items()}
        msg = LocalUpdate(run_id=rs.run_id, round=rs.round, intersection=self.x, weights=weights_to_wire(trained),
                          density=DENSITY[self.x], samples=10, train_loss=0.1, steps=1)
        self.bus.put(keys.cloud_update(self.x), encode(msg if self.signing_key is None else sign(msg, self.signing_key)))


def run_in_thread(ca: CloudAggregator, timeout_s: float = 30.0) -> None:
    failures: list[BaseException] = []
    thread = threading.Thread(target=lambda: _catching(ca.run, failures), daemon=True)
    thread.start()
    thread.join(timeout_s)
    if thread.is_alive():
        ca.stop.set()
        thread.join(5.0)
        pytest.fail("the aggregator did not finish its rounds")
    assert not failures, failures


def _catching(fn, failures: list) -> None:
    try:
        fn()
    except BaseException as exc:  # noqa: BLE001 (handed to the test's thread)
        failures.append(exc)


@pytest.mark.parametrize("signed", [False, True])
def test_the_daemon_runs_two_rounds_over_an_in_memory_bus(tmp_path, signed):
    sets = ["federation.rounds=2", "federation.expected_trainers=2", "federation.quorum=2"]
    trainer_keys = {}
    if signed:
        files = init_key_set(tmp_path / "keys", ["A", "B"])
        sets += [f"security.signing_key={files['aggregator']}", f"security.trusted_keys={tmp_path / 'keys' / 'public.json'}"]
        trainer_keys = {x: load_signing_key(files[f"trainer-{x}"]) for x in ("A", "B")}
    cfg = config(tmp_path, *sets)
    network = InMemoryNetwork()
    watcher = network.bus("watcher")
    models: list[GlobalModel] = []
    watcher.subscribe(keys.cloud_model(), lambda m: models.append(decode(payload_bytes(m.payload), GlobalModel)))
    trainers = [FakeTrainer(network, x, trainer_keys.get(x)) for x in ("A", "B")]

    ca = CloudAggregator(cfg, network.bus("aggregator"), StopFlag(install=False))
    run_in_thread(ca)
    stats = ca.stats()
    assert stats["next_round"] == 2 and stats["version"] == 2 and stats["rejected"] == {}
    assert [(r["round"], r["updates"], sorted(r["intersections"])) for r in stats["rounds"]] == [(0, 2, ["A", "B"]), (1, 2, ["A", "B"])]
    assert [(m.round, m.version, m.run_id) for m in models] == [(0, 1, stats["run_id"]), (1, 2, stats["run_id"])]
    if signed:
        assert all(TrustedKeys.load(tmp_path / "keys" / "public.json").problem(m) is None for m in models)
    saved = load_latest_checkpoint(cfg.federation.checkpoint_dir)
    assert (saved.round, saved.version) == (1, 2)
    np.testing.assert_array_equal(wire_to_arrays(models[-1].weights)["fc1.weight"], saved.arrays["fc1.weight"])
    assert not network.get(keys.CLOUD_ROUND)  # the aggregator's queryables went with it

    again = CloudAggregator(cfg, network.bus("aggregator-2"), StopFlag(install=False))
    assert (again.core.run_id, again.core.next_round) == (stats["run_id"], 2)
    run_in_thread(again)  # nothing left to run: it puts the last model again and ends
    assert [(m.round, m.version) for m in models[2:]] == [(1, 2)]
    assert [t.bus.puts for t in trainers] == [{keys.cloud_update(x): 2} for x in ("A", "B")]  # one update a round each


def test_the_daemon_gives_up_with_quorum_error_when_no_trainer_answers(tmp_path, caplog):
    cfg = config(tmp_path, "federation.round_deadline_s=0.05", "federation.max_round_retries=1")
    network = InMemoryNetwork()
    silent = network.bus("trainer-A")
    token = silent.declare_token(keys.alive(keys.ROLE_ET, "A"))  # alive, but it never sends an update
    ca = CloudAggregator(cfg, network.bus("aggregator"), StopFlag(install=False))
    with caplog.at_level(logging.INFO, logger="ducf.aggregator"), pytest.raises(QuorumError):
        ca.run()
    assert [r.getMessage() for r in caplog.records if r.getMessage() in ("round_started", "quorum_missed")] == [
        "round_started", "quorum_missed", "round_started", "quorum_missed"]  # both misses logged before it gives up
    assert not network.get(keys.cloud_model()) and ca.stats()["rounds"] == []
    token.undeclare()


def test_a_lingering_daemon_keeps_answering_for_the_model_until_stopped(tmp_path):
    cfg = config(tmp_path, "federation.rounds=1", "federation.linger=true")
    network = InMemoryNetwork()
    trainer = FakeTrainer(network, "A")
    ca = CloudAggregator(cfg, network.bus("aggregator"), StopFlag(install=False))
    failures: list[BaseException] = []
    thread = threading.Thread(target=lambda: _catching(ca.run, failures), daemon=True)
    thread.start()
    deadline = time.monotonic() + 20
    while not ca.stats()["rounds"] and time.monotonic() < deadline:
        time.sleep(0.02)
    time.sleep(0.1)
    assert thread.is_alive()  # its one round is done, and it stays
    (reply,) = trainer.bus.get(keys.cloud_model(), 1.0)
    assert decode(payload_bytes(reply.payload), GlobalModel).version == 1
    ca.stop.set()
    thread.join(5.0)
    assert not thread.is_alive() and not failures
