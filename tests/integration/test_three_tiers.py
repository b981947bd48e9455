"""All tiers as real processes over a real Zenoh router on 127.0.0.1 (random free ports)."""

from __future__ import annotations

import sqlite3

import numpy as np
import pytest

from deploy.launcher import Processes, run_up
from deploy.watcher import TrafficWatcher
from tests.integration.harness import FAST, arrays, log_events, refused, wait_for

pytestmark = pytest.mark.integration
ETA = 0.9  # federation.server_lr default


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    """One short federated training: 2 intersections, 4 rounds, p = 0.2, every payload captured."""
    out = tmp_path_factory.mktemp("up")
    watcher = TrafficWatcher(keep_payloads=True)
    summary = run_up(
        [("A", 600.0), ("B", 1800.0)], out, [*FAST, "federation.rounds=4", "learning.discard_factor=0.2"],
        evaluate_seconds=0, progress=False, watcher=watcher,
    )
    return summary, watcher, out


def test_every_tier_saw_the_others_traffic(run):
    summary, watcher, _ = run
    assert summary["exit_codes"] == {"vehicle-A": 0, "vehicle-B": 0, "trainer-A": 0, "trainer-B": 0, "aggregator": 0}
    for link in ("VI->ET", "ET->VI", "ET->CA", "CA->ET"):
        assert summary["links"][link]["messages"] > 0 and summary["links"][link]["bytes"] > 0, link
    assert len(summary["rounds"]) == 4 and [r["round"] for r in summary["rounds"]] == [0, 1, 2, 3]
    for x in ("A", "B"):
        s = summary["intersections"][x]
        assert s["received_by_trainer"] > 0 and s["train_steps"] == 4 * 60
        assert len(s["train_loss"]) == 4


def test_trainers_loss_falls(run):
    summary, _, _ = run
    for x, s in summary["intersections"].items():
        losses = [loss for _, loss in s["train_loss"]]
        assert losses[-1] < 0.5 * losses[0], (x, losses)


def test_global_model_changes_each_round_and_is_the_density_weighted_combination(run):
    _, watcher, _ = run
    globals_ = {g.round: arrays(g.weights) for g in watcher.global_models}
    starts = {r.round: arrays(r.weights) for r in watcher.round_starts}  # the last RoundStart per round wins
    assert sorted(globals_) == [0, 1, 2, 3]
    for r in range(4):
        updates = {u.intersection: u for u in watcher.updates if u.round == r}
        assert set(updates) == {"A", "B"}
        densities = np.array([updates[x].density for x in ("A", "B")])
        gamma = densities / densities.sum()  # density-aware: 600:1800 = 1:3
        assert np.allclose(gamma, [0.25, 0.75])
        previous = starts[r]
        for name, w in previous.items():
            mix = sum(g * arrays(updates[x].weights)[name].astype(np.float64) for g, x in zip(gamma, ("A", "B")))
            expected = w + ETA * (mix - w)
            assert np.allclose(globals_[r][name], expected, atol=1e-6), (r, name)
        if r:
            assert any(not np.allclose(globals_[r][n], globals_[r - 1][n]) for n in previous), r
            assert all(np.array_equal(starts[r][n], globals_[r - 1][n]) for n in previous)  # round r starts from r−1


def test_loss_aware_selection_uploads_fewer_and_both_ends_agree(run):
    summary, watcher, out = run
    experience_msgs = 0
    for x, s in summary["intersections"].items():
        assert 0 < s["uploaded"] < s["generated"], x
        assert s["discarded"] == s["generated"] - s["uploaded"]
        assert s["received_by_trainer"] == s["uploaded"], x  # nothing lost between the two ends
        with sqlite3.connect(out / "experience" / f"{x}.sqlite") as db:
            assert db.execute("SELECT COUNT(*) FROM experience").fetchone()[0] == s["uploaded"]
        experience_msgs += s["uploaded"]
    assert watcher.by_kind["experience"][0] == experience_msgs  # and the router saw exactly those


def test_an_edge_trainer_restarted_mid_run_keeps_its_experience_and_an_aggregator_resumes(tmp_path):
    from common.zenoh_session import embedded_router, free_tcp_port

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    sets = [*FAST, "federation.rounds=8", f"store.path={tmp_path / 'store'}", f"federation.checkpoint_dir={tmp_path / 'ckpt'}"]
    watcher = TrafficWatcher(keep_payloads=True)
    with embedded_router([endpoint]) as router:
        sub = router.declare_subscriber("ducf/**", watcher)
        procs = Processes(tmp_path, endpoint, sets, None)
        try:
            procs.start("aggregator", "aggregator")
            procs.start("trainer-A", "trainer", "--intersection", "A", "--density", "1500")
            procs.start("vehicle-A", "vehicle", "--intersection", "A", "--density", "1500")
            wait_for(lambda: len(watcher.global_models) >= 1, 90, "round 0 to be aggregated")

            assert procs.stop("trainer-A") == 0
            stored = procs.read_stats("trainer-A")["stored"]
            assert stored > 0
            procs.start("trainer-A", "trainer", "--intersection", "A", "--density", "1500")
            log = tmp_path / "logs" / "trainer-A.log"
            wait_for(lambda: len(log_events(log, "trainer_started")) == 2, 60, "the trainer to restart")
            assert int(log_events(log, "trainer_started")[1]["stored"]) == stored
            send_bad_messages(router)

            wait_for(lambda: len(watcher.global_models) >= 2, 90, "round 1 to be aggregated")
            assert procs.stop("aggregator") == 0
            from cloud_aggregator.checkpoint import load_latest_checkpoint

            last = load_latest_checkpoint(tmp_path / "ckpt").round  # what the stopped aggregator saved
            assert last < 7, "all rounds finished before the aggregator could be stopped"
            starts_before = len(watcher.round_starts)
            procs.start("aggregator", "aggregator")
            ca_log = tmp_path / "logs" / "aggregator.log"
            wait_for(lambda: len(log_events(ca_log, "aggregator_started")) == 2, 60, "the aggregator to restart")
            send_bad_messages(router)
            wait_for(lambda: procs.tiers["aggregator"].process.poll() is not None, 180, "the resumed aggregator to finish")
            assert procs.tiers["aggregator"].process.returncode == 0
            started = log_events(tmp_path / "logs" / "aggregator.log", "aggregator_started")
            assert int(started[1]["resume_round"]) == last + 1
            resumed = [r.round for r in watcher.round_starts[starts_before:]]
            assert resumed[0] == last + 1 and sorted({g.round for g in watcher.global_models}) == list(range(8))
        finally:
            codes = procs.stop_all()
            sub.undeclare()
    assert codes == {"vehicle-A": 0, "trainer-A": 0, "aggregator": 0}
    # the bad messages were counted and dropped; nobody died of them
    assert refused(procs.read_stats("trainer-A"), "experience") >= 2
    assert refused(procs.read_stats("vehicle-A"), "edge_model") >= 1
    assert refused(procs.read_stats("aggregator"), "local_update") >= 1


def send_bad_messages(session) -> None:
    """Garbage, a wrong kind, a non-finite model and a wrong-shaped update, on the tiers' own keys."""
    import msgpack

    from common import keys
    from common.codec import encode, weights_to_wire
    from common.messages import LocalUpdate

    nan_weights = {"schema_version": 1, "kind": "round_start", "round": 99, "deadline_s": 5.0, "strategy": "density",
                   "global_version": 0, "weights": {"tensors": {"w": {"shape": [1], "dtype": "float32",
                                                                       "data": np.array([np.nan], np.float32).tobytes()}},
                                                     "checksum": "0" * 64}}
    wrong_shape = LocalUpdate(run_id="0123456789abcdef", round=0, intersection="A", weights=weights_to_wire({"w": np.ones(3)}), density=1.0,
                              samples=1, train_loss=0.1, steps=1)
    for key, payload in (
        (keys.experience("A", "intruder"), b"\x00garbage"),
        (keys.experience("A", "intruder"), msgpack.packb({"kind": "experience", "schema_version": 7})),
        (keys.CLOUD_ROUND, msgpack.packb(nan_weights)),
        (keys.cloud_update("A"), encode(wrong_shape)),
        (keys.edge_model("A"), b"not a model"),
    ):
        session.put(key, payload)


def test_batched_experience_mode_end_to_end(tmp_path):
    """vehicle.batched = true: one experience_batch message per step; every uploaded experience is stored."""
    summary = run_up([("A", 1200.0)], tmp_path, [*FAST, "federation.rounds=2", "vehicle.batched=true"],
                     evaluate_seconds=0, progress=False)
    assert summary["exit_codes"] == {"vehicle-A": 0, "trainer-A": 0, "aggregator": 0}
    assert [r["round"] for r in summary["rounds"]] == [0, 1]
    s = summary["intersections"]["A"]
    assert s["uploaded"] > 0 and s["received_by_trainer"] == s["uploaded"] == s["stored"]
    assert summary["by_kind"]["experience_batch"]["messages"] > 0 and "experience" not in summary["by_kind"]
