"""A client that answers every global model while `ducf up` runs with forged copies — negated weights (same
run, round, version and signature, checksum recomputed), an unsigned copy, a version of 2⁴⁰, and a replay
of the run's first model: the run's result is still the aggregator's, every kind is refused and counted,
and learning on the road goes on."""

from __future__ import annotations

import json
import threading

import numpy as np
import pytest
import zenoh

from cloud_aggregator.checkpoint import load_latest_checkpoint
from common import keys
from common.codec import decode, encode, weights_to_wire, wire_to_arrays
from common.messages import GlobalModel
from common.model_file import read_model_message
from common.zenoh_session import free_tcp_port, make_config
from common.config import load_config
from deploy.launcher import run_up
from tests.integration.harness import FAST

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")


def test_forged_global_models_do_not_replace_the_runs_result(tmp_path):
    port = free_tcp_port()
    forged: list[int] = []
    stop = threading.Event()

    def forger() -> None:
        params = load_config(None, [f'zenoh.connect=["tcp/127.0.0.1:{port}"]']).zenoh
        session = None
        while session is None and not stop.is_set():
            try:
                session = zenoh.open(make_config(params, connect_timeout_s=1.0))
            except Exception:
                stop.wait(0.2)
        if session is None:
            return
        mine: set[bytes] = set()
        first: list[bytes] = []

        def answer(sample) -> None:
            payload = sample.payload.to_bytes()
            if payload in mine:
                return  # our own copy, delivered back to us
            msg = decode(payload, GlobalModel)
            evil = {n: -a for n, a in wire_to_arrays(msg.weights).items()}
            copies = [encode(msg.model_copy(update={"weights": weights_to_wire(evil)})),
                      encode(msg.model_copy(update={"signature": None})),
                      encode(msg.model_copy(update={"version": 2**40}))]
            if first and msg.round == 2:  # not the last round's: the trainer is still there to refuse it
                copies.append(first[0])  # a replay of round 0's model: signed by the aggregator, but old
            first.append(payload)
            for copy in copies:
                mine.add(copy)
                session.put(keys.cloud_model(), copy)
            forged.append(msg.round)

        sub = session.declare_subscriber(keys.cloud_model(), answer)
        stop.wait()
        sub.undeclare()
        session.close()

    thread = threading.Thread(target=forger, daemon=True)
    thread.start()
    try:
        summary = run_up([("A", 900.0)], tmp_path, [*FAST, "federation.rounds=4"], port=port, evaluate_seconds=0, progress=False)
    finally:
        stop.set()
        thread.join(30)
    assert forged, "the forger never saw a global model"
    assert sorted(r["round"] for r in summary["rounds"]) == [0, 1, 2, 3]
    result = read_model_message(summary["global_model"])
    ckpt = load_latest_checkpoint(tmp_path / "aggregator")
    assert (result.round, result.version) == (ckpt.round, ckpt.version) == (3, 4)
    got = wire_to_arrays(result.weights)
    assert got.keys() == ckpt.arrays.keys()
    for name, array in ckpt.arrays.items():
        assert got[name].tobytes() == np.asarray(array, dtype=np.float32).tobytes(), name
    refused = summary["refusals"]["trainer-A"]
    for reason in ("bad_signature", "unsigned", "older_version"):  # forged, unsigned, replayed
        assert refused.get(f"global_model:{reason}", 0) >= 1, refused
    # learning on the road went on: the trainer adopted the last round's model and its vehicles drove it
    trainer = json.loads((tmp_path / "stats" / "trainer-A.json").read_text())
    assert trainer["global_version"] == 4
