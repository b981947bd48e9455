"""Aggregator checkpoints: exact round trip, the newest three kept, a damaged newest file skipped."""

from __future__ import annotations

import logging

import msgpack
import numpy as np
import pytest

from cloud_aggregator.checkpoint import Checkpoint, load_latest_checkpoint, read_checkpoint, save_checkpoint
from common.policy import expected_shapes, initial_arrays


def checkpoint(round_: int) -> Checkpoint:
    return Checkpoint(round=round_, arrays=initial_arrays(round_), strategy="density",
                      version=round_ + 1, extra={"late_updates": 2, "densities": {"x0": 300.0}})


def assert_same(a: Checkpoint, b: Checkpoint) -> None:
    assert (a.round, a.strategy, a.version, a.extra) == (b.round, b.strategy, b.version, b.extra)
    assert set(a.arrays) == set(b.arrays)
    for name, value in a.arrays.items():
        assert b.arrays[name].dtype == np.float32
        np.testing.assert_array_equal(b.arrays[name], value)


def test_round_trip_is_exact(tmp_path):
    path = save_checkpoint(tmp_path / "ckpt", checkpoint(7))
    assert path.name == "round-00007.ducf"
    loaded = load_latest_checkpoint(tmp_path / "ckpt", expected_shapes())
    assert_same(checkpoint(7), loaded)
    assert not list((tmp_path / "ckpt").glob(".*"))  # no temporary file left behind


def test_keeps_the_newest_three(tmp_path):
    for r in range(6):
        save_checkpoint(tmp_path, checkpoint(r))
    assert sorted(p.name for p in tmp_path.iterdir()) == ["round-00003.ducf", "round-00004.ducf", "round-00005.ducf"]
    assert load_latest_checkpoint(tmp_path).round == 5


@pytest.mark.parametrize("damage", ["truncate", "garbage", "not_a_map", "bad_schema", "wrong_round"])
def test_skips_a_damaged_newest_file(tmp_path, damage, caplog):
    save_checkpoint(tmp_path, checkpoint(1))
    newest = save_checkpoint(tmp_path, checkpoint(2))
    data = newest.read_bytes()
    if damage == "truncate":
        newest.write_bytes(data[: len(data) // 2])
    elif damage == "garbage":
        newest.write_bytes(b"\xc1" * 64)
    elif damage == "not_a_map":
        newest.write_bytes(msgpack.packb([1, 2, 3]))
    else:
        obj = msgpack.unpackb(data)
        obj.update({"schema_version": 99} if damage == "bad_schema" else {"round": 1})
        newest.write_bytes(msgpack.packb(obj, use_bin_type=True))
    with caplog.at_level(logging.WARNING, logger="cloud_aggregator.checkpoint"):
        loaded = load_latest_checkpoint(tmp_path)
    assert_same(checkpoint(1), loaded)
    assert "round-00002.ducf" in caplog.text


def test_shape_mismatch_and_checksum_are_refused(tmp_path):
    path = save_checkpoint(tmp_path, checkpoint(0))
    with pytest.raises(ValueError, match="shape"):
        read_checkpoint(path, expected_shapes(hidden=32))
    obj = msgpack.unpackb(path.read_bytes())
    tensor = obj["weights"]["tensors"]["out.bias"]
    tensor["data"] = np.array([123.0], np.float32).tobytes()
    path.write_bytes(msgpack.packb(obj, use_bin_type=True))
    with pytest.raises(ValueError, match="checksum"):
        read_checkpoint(path)
    assert load_latest_checkpoint(tmp_path) is None


def test_missing_or_empty_directory_gives_none(tmp_path):
    assert load_latest_checkpoint(tmp_path / "nowhere") is None
    assert load_latest_checkpoint(tmp_path) is None
    (tmp_path / "notes.txt").write_text("not a checkpoint")
    assert load_latest_checkpoint(tmp_path) is None


def test_rejects_unserialisable_extra(tmp_path):
    bad = checkpoint(0)
    bad.extra = {"x": object()}
    with pytest.raises(ValueError, match="extra"):
        save_checkpoint(tmp_path, bad)
    assert not list(tmp_path.iterdir())


def test_a_damaged_or_out_of_bounds_newest_file_is_quarantined(tmp_path):
    save_checkpoint(tmp_path, checkpoint(1))
    big = checkpoint(2)
    big.arrays = {n: a * 1e5 for n, a in big.arrays.items()}
    save_checkpoint(tmp_path, big)
    (tmp_path / "round-00003.ducf").write_bytes(b"\xc1" * 64)
    seen = []
    loaded = load_latest_checkpoint(tmp_path, max_abs=1e3, on_quarantine=lambda path, why: seen.append((path.name, why)))
    assert loaded.round == 1
    assert [name for name, _ in seen] == ["round-00003.ducf", "round-00002.ducf"] and "exceed" in seen[1][1]
    assert sorted(p.name for p in tmp_path.iterdir()) == [
        "round-00001.ducf", "round-00002.ducf.quarantined", "round-00003.ducf.quarantined"]
    assert load_latest_checkpoint(tmp_path, max_abs=1e3).round == 1  # quarantined files are never read again
