"""All three tiers in one process: vehicle interactors, edge trainers and the aggregator over the in-memory bus.

The daemons are the very classes the CLI runs (`ducf vehicle`, `ducf trainer`, `ducf aggregator`), each
on its own thread, wired to one :class:`common.bus.InMemoryNetwork` instead of a Zenoh router. A few
federated rounds take seconds, so what the protocol promises end to end is checked here; the tests with
real processes (tests/integration/) keep what only processes show: a router, signals, restarts, bytes
on a socket.
"""

from __future__ import annotations

import threading
import time

import pytest

from cloud_aggregator.daemon import CloudAggregator
from common import keys
from common.bus import InMemoryNetwork
from common.codec import decode
from common.config import load_config
from common.messages import GlobalModel
from common.runtime import StopFlag
from edge_trainer.daemon import EdgeTrainer
from vehicle_interactor.daemon import VehicleInteractor

SITES = {"A": 600.0, "B": 1800.0}
ROUNDS = 3


def config(tmp_path, **extra):
    return load_config(overrides={
        "federation.rounds": ROUNDS, "federation.local_steps": 40, "federation.round_deadline_s": 30,
        "federation.expected_trainers": len(SITES), "learning.steps_per_sim_second": 10, "learning.publish_every": 20,
        "store.path": str(tmp_path / "experience"), "federation.checkpoint_dir": str(tmp_path / "aggregator"), **extra})


class Federation:
    """The daemons of one run on one in-memory network, each on a thread; stopped by :meth:`stop`."""

    def __init__(self, cfg):
        self.network = InMemoryNetwork()
        self.cfg = cfg
        self.stops = {name: StopFlag(install=False) for name in ["aggregator", *(f"{r}-{x}" for x in SITES for r in ("trainer", "vehicle"))]}
        self.buses = {name: self.network.bus(name) for name in self.stops}
        self.aggregator = CloudAggregator(cfg, self.buses["aggregator"], self.stops["aggregator"])
        self.trainers = {x: EdgeTrainer(cfg, self.buses[f"trainer-{x}"], x, d, self.stops[f"trainer-{x}"]) for x, d in SITES.items()}
        self.vehicles = {x: VehicleInteractor(cfg, self.buses[f"vehicle-{x}"], x, d, self.stops[f"vehicle-{x}"]) for x, d in SITES.items()}
        self.errors: list[BaseException] = []
        self.threads = [self._thread("aggregator", self.aggregator)]
        self.threads += [self._thread(f"trainer-{x}", t) for x, t in self.trainers.items()]
        self.threads += [self._thread(f"vehicle-{x}", v) for x, v in self.vehicles.items()]

    def _thread(self, name, daemon) -> threading.Thread:
        def body():
            try:
                daemon.run()
            except BaseException as exc:  # noqa: BLE001 (re-raised by the test)
                self.errors.append(exc)
        thread = threading.Thread(target=body, name=name, daemon=True)
        thread.start()
        return thread

    def stop(self) -> None:
        for flag in self.stops.values():
            flag.set()
        for thread in self.threads:
            thread.join(30)


@pytest.fixture(scope="module")
def finished(tmp_path_factory):
    tmp = tmp_path_factory.mktemp("federation")
    watched: list[GlobalModel] = []
    fed = None
    started = time.monotonic()
    try:
        fed = Federation(config(tmp))
        viewer = fed.network.bus("viewer")
        viewer.subscribe(keys.cloud_model(), lambda m: watched.append(decode(m.payload, GlobalModel)))
        fed.threads[0].join(120)  # the aggregator returns after its last round
        assert not fed.threads[0].is_alive(), "the aggregator did not finish its rounds in 120 s"
        time.sleep(0.3)  # the last global model reaches the trainers and, through them, the vehicles
    finally:
        if fed is not None:
            fed.stop()
    return fed, watched, time.monotonic() - started


def test_several_rounds_complete_in_seconds_with_every_site_in_every_round(finished):
    fed, watched, seconds = finished
    assert not fed.errors, fed.errors
    history = fed.aggregator.stats()["rounds"]
    assert [r["round"] for r in history] == list(range(ROUNDS))
    assert all(sorted(r["intersections"]) == sorted(SITES) for r in history), history
    assert [g.version for g in watched] == list(range(1, ROUNDS + 1))  # each round's model once, versions counting rounds
    print(f"{ROUNDS} rounds of {len(SITES)} sites in {seconds:.1f} s")


def test_experience_stays_at_the_edge_and_arrives_whole(finished):
    fed, _, _ = finished
    for x, trainer in fed.trainers.items():
        stats, vehicle = trainer.stats(), fed.vehicles[x].stats()
        assert stats["received"] == vehicle["uploaded"] > 0, x  # nothing lost, nothing invented
        assert stats["rejected"] == {}, stats["rejected"]
        assert [u["round"] for u in stats["updates"]] == list(range(ROUNDS))
    # what crossed to the cloud is models only: the aggregator put round starts and global models, nothing else
    assert set(fed.buses["aggregator"].puts) <= {keys.CLOUD_ROUND, keys.cloud_model()}
    experience = sum(n for name, n in fed.network.bytes_put.items() if name.startswith("vehicle-"))
    to_cloud = sum(n for name, n in fed.network.bytes_put.items() if name.startswith("trainer-"))
    assert experience > 0 and to_cloud > 0


def test_the_vehicles_drive_a_model_descended_from_the_last_global_one(finished):
    fed, watched, _ = finished
    for x, vehicle in fed.vehicles.items():
        stats = vehicle.stats()
        assert stats["model_source"] == "edge" and stats["global_version"] >= ROUNDS - 1, (x, stats["global_version"])
        assert fed.trainers[x].stats()["global_version"] == watched[-1].version
