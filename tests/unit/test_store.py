"""The experience store: survives a restart (and a crash), stays bounded, refuses bad input whole."""

from __future__ import annotations

import subprocess
import sys
import textwrap

import numpy as np
import pytest

from edge_trainer.store import ExperienceStore


def batch(n: int, start: int = 0) -> dict:
    """n distinguishable experiences: state row i is filled with start + i, action = start + i."""
    values = np.arange(start, start + n, dtype=np.float32)
    return dict(states=np.repeat(values[:, None], 24, axis=1), actions=values, sim_times=values * 0.1,
                vehicles=[f"v{i}" for i in range(start, start + n)],
                losses=np.where(values % 2 == 0, np.nan, values))


def test_reopen_has_same_contents(tmp_path):
    path = tmp_path / "deep" / "dir" / "x.sqlite"
    store = ExperienceStore(path, max_records=100)
    store.add(**batch(5))
    store.add(**batch(3, start=5))
    store.set_meta("step", 1234)
    states, actions = store.states, store.actions
    sample = store.sample(np.random.default_rng(7), 16)
    store.close()
    del store
    with ExperienceStore(path, max_records=100) as again:
        assert len(again) == 8 and again.total_added == 8
        np.testing.assert_array_equal(again.states, states)
        np.testing.assert_array_equal(again.actions, actions)
        assert again.get_meta("step") == 1234
        for got, want in zip(again.sample(np.random.default_rng(7), 16), sample):
            np.testing.assert_array_equal(got, want)


def test_survives_a_process_that_dies_without_closing(tmp_path):
    path = tmp_path / "x.sqlite"
    script = textwrap.dedent(f"""
        import os, numpy as np
        from edge_trainer.store import ExperienceStore
        s = ExperienceStore({str(path)!r}, max_records=50)
        s.add(np.ones((4, 24), np.float32), np.ones(4), np.arange(4.0), ["a"] * 4, np.full(4, np.nan))
        s.set_meta("step", 9)
        os._exit(0)
    """)
    subprocess.run([sys.executable, "-c", script], check=True, timeout=60)
    with ExperienceStore(path, max_records=50) as store:
        assert len(store) == 4 and store.get_meta("step") == 9
        np.testing.assert_array_equal(store.states, np.ones((4, 24), np.float32))


def test_bound_drops_the_oldest(tmp_path):
    path = tmp_path / "x.sqlite"
    with ExperienceStore(path, max_records=10) as store:
        for start in range(0, 25, 3):  # 27 records in adds of 3: the ring wraps unevenly
            store.add(**batch(3, start=start))
        assert len(store) == 10 and store.total_added == 27
        np.testing.assert_array_equal(store.actions, np.arange(17, 27))
        store.add(**batch(15, start=100))  # one add bigger than the bound
        np.testing.assert_array_equal(store.actions, np.arange(105, 115))
        assert store.total_added == 42
        assert set(np.unique(store.sample(np.random.default_rng(0), 500)[1])) == set(range(105, 115))
    with ExperienceStore(path, max_records=10) as again:
        np.testing.assert_array_equal(again.actions, np.arange(105, 115))
        np.testing.assert_array_equal(again.states[:, 0], np.arange(105, 115))
    with ExperienceStore(path, max_records=4) as smaller:  # a lowered bound applies on open
        np.testing.assert_array_equal(smaller.actions, np.arange(111, 115))


def test_mirror_grows_then_wraps(tmp_path):
    with ExperienceStore(tmp_path / "x.sqlite", max_records=3000) as store:
        for start in range(0, 7000, 700):  # capacity 1024 → 2048 → 3000, then the ring wraps
            store.add(**batch(700, start=start))
            n = min(start + 700, 3000)
            np.testing.assert_array_equal(store.actions, np.arange(start + 700 - n, start + 700))
        np.testing.assert_array_equal(store.states[:, 5], np.arange(4000, 7000))


@pytest.mark.parametrize("change, message", [
    (dict(states=np.zeros((3, 23), np.float32)), "states must have shape"),
    (dict(states=np.zeros(24, np.float32)), "states must have shape"),
    (dict(states=np.where(np.eye(3, 24) > 0, np.nan, 0).astype(np.float32)), "states contain NaN"),
    (dict(actions=np.array([0.0, np.nan, 1.0])), "actions contain NaN"),
    (dict(actions=np.zeros(2)), r"actions must have shape \(3,\)"),
    (dict(actions=np.array([0.0, 1e39, 1.0])), "actions exceed the float32 range"),
    (dict(sim_times=np.array([0.0, np.inf, 1.0])), "sim_times contain NaN or inf"),
    (dict(vehicles=["a", "b"]), "vehicles must be 3 ids of 1 to 64 characters"),
    (dict(losses=np.array([0.0, -1.0, 1.0])), "losses must be non-negative"),
    (dict(losses=np.array([0.0, np.inf, 1.0])), "losses must be non-negative"),
])
def test_rejects_bad_input_and_stores_nothing(tmp_path, change, message):
    with ExperienceStore(tmp_path / "x.sqlite", max_records=10) as store:
        store.add(**batch(2))
        with pytest.raises(ValueError, match=message):
            store.add(**{**batch(3, start=10), **change})
        assert len(store) == 2 and store.total_added == 2
    with ExperienceStore(tmp_path / "x.sqlite", max_records=10) as again:
        np.testing.assert_array_equal(again.actions, [0, 1])


def test_sample_shapes_and_empty(tmp_path):
    with ExperienceStore(tmp_path / "x.sqlite", max_records=10) as store:
        with pytest.raises(ValueError, match="empty"):
            store.sample(np.random.default_rng(0), 4)
        store.add(**batch(3))
        states, actions = store.sample(np.random.default_rng(0), 48)
        assert states.shape == (48, 24) and states.dtype == np.float32
        assert actions.shape == (48,) and actions.dtype == np.float32
        np.testing.assert_array_equal(states[:, 0], actions)  # rows stay paired
        store.add(np.empty((0, 24)), [], [], [])  # an empty add is a no-op
        assert len(store) == 3


def test_meta_persists_and_rejects_non_json(tmp_path):
    path = tmp_path / "x.sqlite"
    with ExperienceStore(path, max_records=10) as store:
        assert store.get_meta("step") is None and store.get_meta("step", 0) == 0
        store.set_meta("step", 1)
        store.set_meta("step", 2)
        store.set_meta("info", {"round": 3, "ids": ["a", "b"]})
        with pytest.raises(ValueError, match="not JSON"):
            store.set_meta("bad", float("nan"))
    with ExperienceStore(path, max_records=10) as again:
        assert again.get_meta("step") == 2 and again.get_meta("info") == {"round": 3, "ids": ["a", "b"]}


def test_rows_failing_validation_are_quarantined_on_open(tmp_path):
    """Rows read back from the file are held to the bounds (rows that arrive are held to them at receipt:
    test_trust_boundary's test_trainer_refuses_out_of_bounds_rows_at_receipt)."""
    import sqlite3

    from common.config import load_config
    from common.validation import Bounds

    bounds = Bounds.from_config(load_config())
    path = tmp_path / "x.sqlite"
    with ExperienceStore(path, max_records=100, bounds=bounds) as store:
        good = batch(4)
        good["states"][:] = 1.0
        good["actions"][:] = 0.5
        good["losses"][:] = np.nan
        store.add(**good)
        assert len(store) == 4
    db = sqlite3.connect(path)  # what an older build, a hand edit or a damaged disk may leave behind
    db.execute("INSERT INTO experience (vehicle, sim_time, state, action, loss) VALUES ('w', 1.0, ?, 1e39, NULL)",
               (np.ones(24, np.float32).tobytes(),))
    db.execute("INSERT INTO experience (vehicle, sim_time, state, action, loss) VALUES ('w', 1.0, ?, 0.1, NULL)",
               (b"short",))
    db.execute("INSERT INTO experience (vehicle, sim_time, state, action, loss) VALUES ('w', 1.0, ?, 0.1, NULL)",
               (np.full(24, 1e6, np.float32).tobytes(),))
    db.execute("INSERT INTO meta (key, value) VALUES ('train_steps', '\"lots\"')")
    db.commit()
    db.close()
    with ExperienceStore(path, max_records=100, bounds=bounds) as store:
        assert len(store) == 4 and np.isfinite(store.actions).all() and (np.abs(store.actions) <= 3).all()
        assert store.get_meta("train_steps", 0, valid=lambda v: type(v) is int) == 0
        assert store.quarantined == {"rule_action_out_of_range": 1, "malformed_row": 1, "state_out_of_range": 1,
                                     "meta:train_steps": 1}
    with ExperienceStore(path, max_records=100, bounds=bounds) as store:  # quarantine is kept, not re-counted
        assert len(store) == 4 and store.quarantined == {}
        (n,) = store._db.execute("SELECT count(*) FROM quarantine").fetchone()
        assert n == 3


def test_a_store_poisoned_with_huge_vehicle_ids_reopens_in_bounded_memory(tmp_path):
    """40 rows with a 15 MB vehicle id each (written by an older build, or by hand): opening the store moves
    them aside inside SQLite, never reads them into Python, and keeps at most MAX_QUARANTINE rows aside."""
    import resource
    import sqlite3

    from edge_trainer import store as store_module

    path = tmp_path / "A.sqlite"
    with ExperienceStore(path, max_records=1000) as store:
        store.add(np.zeros((5, 24)), np.zeros(5), np.arange(5.0), ["v1"] * 5)
    db = sqlite3.connect(path)
    huge = "v" * 15_000_000
    db.executemany("INSERT INTO experience (vehicle, sim_time, state, action, loss) VALUES (?, 1.0, ?, 0.0, NULL)",
                   [(huge, np.zeros(24, dtype="<f4").tobytes())] * 40)
    db.commit()
    db.close()
    before = resource.getrusage(resource.RUSAGE_SELF).ru_maxrss
    with ExperienceStore(path, max_records=1000) as store:
        assert len(store) == 5 and store.quarantined == {"malformed_row": 40}
        (longest,) = store._db.execute("SELECT max(length(vehicle)) FROM quarantine").fetchone()
        assert longest == 64
    grown_mb = (resource.getrusage(resource.RUSAGE_SELF).ru_maxrss - before) / 1024
    assert grown_mb < 200, f"opening grew the peak RSS by {grown_mb:.0f} MB for 600 MB of ids"
    with pytest.raises(ValueError, match="ids of 1 to 64"):
        ExperienceStore(tmp_path / "B.sqlite", 10).add(np.zeros((1, 24)), [0.0], [0.0], ["v" * 65])
    # the quarantine is bounded too
    db = sqlite3.connect(path)
    db.executemany("INSERT INTO quarantine (vehicle, sim_time, state, action, loss, reason) VALUES ('v', 0, x'', 0, NULL, 'x')",
                   [()] * (store_module.MAX_QUARANTINE + 50))
    db.commit()
    db.close()
    with ExperienceStore(path, max_records=1000) as store:
        (kept,) = store._db.execute("SELECT count(*) FROM quarantine").fetchone()
        assert kept == store_module.MAX_QUARANTINE


def test_the_row_bound_is_a_byte_bound(tmp_path):
    """Every row is of bounded size (a vehicle id of at most 64 characters, 24 float32, 3 numbers), so
    ``max_records`` bounds the file: measured at full-length ids, under 400 bytes a row."""
    path = tmp_path / "A.sqlite"
    rows = 20_000
    with ExperienceStore(path, max_records=rows) as store:
        for _ in range(rows // 1000 + 2):  # past the bound: the oldest go
            store.add(np.random.default_rng(0).normal(size=(1000, 24)), np.zeros(1000), np.zeros(1000), ["v" * 64] * 1000)
        store._db.execute("PRAGMA wal_checkpoint(TRUNCATE)")
        assert len(store) == rows
    size = path.stat().st_size
    print(f"{size / rows:.0f} bytes per row at {rows} rows with 64-character ids")
    assert size / rows < 400
