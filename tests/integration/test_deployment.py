"""After training: with the aggregator lingering and no trainer alive, a new vehicle drives the final global model."""

import pytest

from common.codec import decode
from common.messages import GlobalModel
from common.model_file import write_model_file
from common.zenoh_session import get_latest, open_session
from tests.integration.harness import log_events, one_intersection, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")

def test_a_vehicle_with_no_trainer_drives_the_last_global_model(tmp_path):
    from common import keys
    from common.config import ZenohParams

    procs, endpoint = one_intersection(tmp_path, "federation.rounds=2", "federation.linger=true", "vehicle.episode_seconds=4")
    try:
        ca_log = tmp_path / "logs" / "aggregator.log"
        wait_for(lambda: log_events(ca_log, "lingering"), 180, "the federation to finish and linger")
        last_version = int(log_events(ca_log, "lingering")[0]["version"])
        # the trainer adopts the last global model and passes it on
        wait_for(lambda: any(int(e["global_version"]) == last_version for e in log_events(tmp_path / "logs" / "trainer-A.log", "global_adopted")),
                 30, "the trainer to adopt the last global model")
        assert procs.stop("vehicle-A") == 0 and procs.stop("trainer-A") == 0  # training is over: no trainer alive
        with open_session(ZenohParams(connect=(endpoint,))) as s:
            final = decode(get_latest(s, keys.cloud_model(), timeout_s=3.0), GlobalModel)
        assert final.version == last_version
        model_file = write_model_file(tmp_path / "final.ducf", final)

        procs.start("deployed-A", "vehicle", "--intersection", "A", "--density", "1200",
                    "--set", "vehicle.learn=false", "--set", "vehicle.mode=model", "--set", "vehicle.episodes=2")
        procs.start("from-file-B", "vehicle", "--intersection", "B", "--density", "600", "--model", str(model_file),
                    "--set", "vehicle.learn=false", "--set", "vehicle.mode=model+rule", "--set", "vehicle.episodes=1")
        for name in ("deployed-A", "from-file-B"):
            wait_for(lambda: procs.tiers[name].process.poll() is not None, 90, f"{name} to drive its episodes")
            assert procs.tiers[name].process.returncode == 0
        deployed = procs.read_stats("deployed-A")
        assert (deployed["model_source"], deployed["global_version"], deployed["mode"]) == ("global", last_version, "model")
        assert len(deployed["episodes"]) == 2 and all(e["global_version"] == last_version for e in deployed["episodes"])
        assert deployed["episodes"][0]["vehicles"] > 0 and deployed["uploaded"] == 0  # it drives, it uploads nothing
        from_file = procs.read_stats("from-file-B")
        assert (from_file["model_source"], from_file["global_version"]) == ("file", last_version)
        assert from_file["episodes"][0]["vehicles"] > 0
    finally:
        codes = procs.stop_all()
    assert all(code == 0 for code in codes.values()), codes
