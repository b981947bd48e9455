"""The global model on the road: which model a vehicle drives, what a trainer adopts, model files."""

import numpy as np
import pytest

from common.codec import encode, weights_to_wire
from common.config import load_config
from common.messages import EdgeModel, GlobalModel
from common.model_file import write_model_file
from common.policy import expected_shapes
from common.runtime import StopFlag
from edge_trainer.daemon import EdgeTrainer
from vehicle_interactor.daemon import VehicleInteractor
from tests.unit.fakes import FakeSession
from tests.unit.test_trainer_rounds import trainer_in_run

RUN = "0123456789abcdef"


def Alive(up: bool) -> tuple[str, bool]:  # noqa: N802 (what a liveliness watcher is called with)
    return "ducf/alive/et/A", up


def cfg(tmp_path, **sets):
    return load_config(None, {"store.path": str(tmp_path / "store"), "federation.checkpoint_dir": str(tmp_path / "ckpt"), **sets})


def weights(seed: int):
    rng = np.random.default_rng(seed)
    return weights_to_wire({n: rng.normal(0, 0.1, s) for n, s in expected_shapes(64).items()})


def global_model(version: int, seed: int = 0, features: str = "reservation", run: str = RUN, rnd: int | None = None) -> bytes:
    return encode(GlobalModel(run_id=run, round=version - 1 if rnd is None else rnd, version=version, weights=weights(seed),
                              strategy="density", state_features=features))


def edge_model(version: int, global_version: int, seed: int = 1) -> bytes:
    return encode(EdgeModel(intersection="A", version=version, global_version=global_version, weights=weights(seed)))


def test_vehicle_drives_the_global_model_only_while_no_trainer_is_alive(tmp_path):
    vi = VehicleInteractor(cfg(tmp_path), FakeSession(), "A", 300.0, StopFlag(install=False))
    vi.on_trainer_alive(*Alive(True))
    vi.on_global(global_model(3))
    assert vi.policy is None  # the trainer passes it on
    vi.on_trainer_alive(*Alive(False))
    vi.on_global(global_model(3))
    assert (vi.model_source, vi.global_version) == ("global", 3)
    vi.on_global(global_model(2))
    assert vi.global_version == 3  # an older one is not taken
    vi.on_global(global_model(10**6))
    assert vi.global_version == 3 and vi.rejects.snapshot() == {"global_model:version_out_of_step": 1}
    vi.on_global(global_model(4, features="paper"))
    assert vi.rejects.snapshot()["global_model:other_state_features"] == 1


def test_vehicle_takes_edge_models_of_the_newest_lineage(tmp_path):
    vi = VehicleInteractor(cfg(tmp_path), FakeSession(), "A", 300.0, StopFlag(install=False))
    vi.on_model(edge_model(5, global_version=2))
    assert (vi.model_source, vi.model_version, vi.global_version) == ("edge", 5, 2)
    vi.on_model(edge_model(6, global_version=1))
    assert vi.model_version == 5 and vi.rejects.snapshot() == {"edge_model:older_global": 1}
    vi.on_model(edge_model(7, global_version=3))
    assert (vi.model_version, vi.global_version) == (7, 3)


def test_vehicle_and_trainer_start_from_a_model_file(tmp_path):
    path = write_model_file(tmp_path / "m.msgpack", GlobalModel(run_id=RUN, round=9, version=10, weights=weights(4), strategy="density"))
    vi = VehicleInteractor(cfg(tmp_path, **{"vehicle.model_file": str(path)}), FakeSession(), "A", 300.0, StopFlag(install=False))
    assert (vi.model_source, vi.global_version) == ("file", 10)
    assert vi.stats()["global_version"] == 10
    vi.on_model(edge_model(1, global_version=0))  # a fresh trainer's random start is older than the file
    assert vi.model_source == "file"
    et = EdgeTrainer(cfg(tmp_path, **{"learning.init_model_file": str(path)}), FakeSession(), "A", 300.0, StopFlag(install=False))
    assert np.array_equal(et.learner.arrays()["fc1.bias"], np.frombuffer(weights(4).tensors["fc1.bias"].data, "<f4"))
    other = cfg(tmp_path, **{"vehicle.model_file": str(path), "state.features": "paper"})
    with pytest.raises(ValueError, match="refused \\(other_state_features"):
        VehicleInteractor(other, FakeSession(), "A", 300.0, StopFlag(install=False))
    (tmp_path / "junk").write_bytes(b"\x00junk")
    with pytest.raises(ValueError, match="--model .*junk"):
        VehicleInteractor(cfg(tmp_path, **{"vehicle.model_file": str(tmp_path / "junk")}), FakeSession(), "A", 300.0,
                          StopFlag(install=False))


def test_trainer_adopts_its_runs_newer_global_model_when_idle(tmp_path):
    session = FakeSession()
    et = EdgeTrainer(cfg(tmp_path), session, "A", 300.0, StopFlag(install=False))
    et.on_global(global_model(3, seed=7))  # not in a run yet (just started): ignored, and the run looked up
    assert et.rounds.pending_global is None and et.rejects.snapshot() == {} and et.rounds.lookup_due
    trainer_in_run(et, RUN, 2)
    et.on_global(global_model(3, seed=7, run="f" * 16))
    assert et.rounds.pending_global is None and et.rejects.snapshot() == {"global_model:other_run": 1}
    et.on_global(global_model(3, seed=7, rnd=10**6))
    assert et.rejects.snapshot()["global_model:round_out_of_step"] == 1
    et.on_global(global_model(3, seed=7, rnd=2))
    et.maybe_adopt_global()
    assert et.rounds.global_version == 3
    assert np.array_equal(et.learner.arrays()["fc1.bias"], np.frombuffer(weights(7).tensors["fc1.bias"].data, "<f4"))
    key, payload = session.puts[-1]
    assert key.endswith("/model")
    from common.codec import decode

    sent = decode(payload, EdgeModel)
    assert sent.global_version == 3 and sent.version == et.version
    et.store.close()
