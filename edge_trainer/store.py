"""The edge trainer's experience database (docs/ARCHITECTURE.md, "Tiers": it survives a restart).

Every accepted experience is a row of one SQLite file in WAL mode, written one transaction per
:meth:`ExperienceStore.add`, so a process that dies mid-run leaves a file that opens again with every
committed record. Sampling never touches SQLite: an in-memory numpy mirror of states and actions,
loaded on open, answers :meth:`ExperienceStore.sample`. Past ``max_records`` the oldest records go,
from the file and the mirror alike.

The mirror is a ring buffer that grows by doubling up to ``max_records``; logical index 0 is always the
oldest record, so the same contents and the same generator give the same sample before and after a
restart. One lock guards the connection and the mirror: a Zenoh callback thread may add while the
training loop samples. One process owns a file (the mirror assumes nobody else writes it).

The bounds of a row (:func:`common.validation.experience_row_problems`) are checked once per source.
Rows that arrive are checked at receipt, where a refusal is counted per reason (the trainer's
``drain_inbox``), so :meth:`add` holds them only to shape, dtype and finiteness: guards against a
caller's mistake, not against a peer. Rows read back from the file are another source, one no receipt
check has seen since it was written (an older build's, a hand edit, a damaged disk): given
:class:`common.validation.Bounds`, opening a file moves every row that fails them into a ``quarantine``
table, counted in :attr:`quarantined`, so a restarted trainer never trains on it.
"""

from __future__ import annotations

import json
import logging
import sqlite3
import threading
from collections.abc import Sequence
from pathlib import Path
from typing import Any

import numpy as np

from common.keys import MAX_ID_LEN
from common.state_layout import STATE_BYTES, STATE_DIM, STATE_DTYPE
from common.validation import ROW_REASONS, Bounds, experience_row_problems

log = logging.getLogger(__name__)
#: quarantined rows kept for inspection (the newest); older ones are deleted when the store is opened
MAX_QUARANTINE = 10_000

_SCHEMA = """
CREATE TABLE IF NOT EXISTS experience (
    id INTEGER PRIMARY KEY AUTOINCREMENT,
    vehicle TEXT NOT NULL,
    sim_time REAL NOT NULL,
    state BLOB NOT NULL,
    action REAL NOT NULL,
    loss REAL
);
CREATE TABLE IF NOT EXISTS meta (key TEXT PRIMARY KEY, value TEXT NOT NULL);
CREATE TABLE IF NOT EXISTS quarantine (
    id INTEGER PRIMARY KEY, vehicle, sim_time, state, action, loss, reason TEXT NOT NULL
);
"""


def _column(name: str, values: Any, n: int) -> np.ndarray:
    """A finite float64 vector of length n, or ValueError naming the column."""
    array = np.asarray(values, dtype=np.float64)
    if array.shape != (n,):
        raise ValueError(f"{name} must have shape ({n},), got {array.shape}")
    if not np.isfinite(array).all():
        raise ValueError(f"{name} contain NaN or inf")
    return array


class ExperienceStore:
    """Persistent, size-bounded store of (vehicle, sim time, state, rule action, selection loss)."""

    def __init__(self, path: str | Path, max_records: int, bounds: Bounds | None = None) -> None:
        if max_records < 1:
            raise ValueError(f"max_records must be at least 1, got {max_records}")
        self.path = Path(path)
        self.max_records = int(max_records)
        self.bounds = bounds
        self.quarantined: dict[str, int] = {}  # reason → rows moved aside when this file was opened
        self.path.parent.mkdir(parents=True, exist_ok=True)
        self._lock = threading.Lock()
        # isolation_level=None: autocommit, transactions are explicit (BEGIN … COMMIT) below.
        self._db = sqlite3.connect(self.path, isolation_level=None, check_same_thread=False)
        self._db.execute("PRAGMA journal_mode=WAL")
        self._db.execute("PRAGMA synchronous=NORMAL")  # in WAL mode: durable across a process crash
        self._db.executescript(_SCHEMA)
        self._states = np.empty((0, STATE_DIM), dtype=np.float32)
        self._actions = np.empty(0, dtype=np.float32)
        self._head = 0  # physical slot of the oldest record
        self._n = 0
        self._load()

    # ------------------------------------------------------------------------------- open / close

    def _load(self) -> None:
        """Read the file once: quarantine what fails validation, trim to the bound (it may have been lowered
        since), fill the mirror with the rest.

        Rows whose vehicle id or state has the wrong type or size are moved aside by SQLite itself, before
        anything is read into Python, and the vehicle ids are never read: opening costs memory for
        ``max_records`` fixed-size rows whatever a peer managed to write (a 15 MB vehicle id included)."""
        with self._lock, self._transaction():
            self._quarantine_oversized()
            rows = self._db.execute("SELECT id, NULL, sim_time, state, action, loss FROM experience ORDER BY id").fetchall()
            states, actions = self._quarantine_invalid(rows)
            self._trim_db(len(actions))  # the oldest rows left are the first of `states`
            self._trim_quarantine()
        states, actions = states[-self.max_records:], actions[-self.max_records:]
        n = len(actions)
        self._grow(n)
        self._states[:n], self._actions[:n] = states, actions
        self._n = n
        if self.quarantined:
            log.warning("experience store %s: quarantined %s", self.path, self.quarantined)
        log.info("experience store %s opened with %d records (%d ever added)", self.path, n, self.total_added)

    def _quarantine_oversized(self) -> None:
        """Move rows with a vehicle id that is not 1 to MAX_ID_LEN characters of text, or a state that is not
        STATE_DIM float32 values, into ``quarantine`` inside SQLite (the caller's transaction); the copy keeps
        the first MAX_ID_LEN characters of the id."""
        bad = (f"typeof(vehicle) != 'text' OR length(vehicle) NOT BETWEEN 1 AND {MAX_ID_LEN} "
               f"OR typeof(state) != 'blob' OR length(state) != {STATE_BYTES}")
        n = self._db.execute(f"SELECT count(*) FROM experience WHERE {bad}").fetchone()[0]
        if n:
            self._db.execute("INSERT OR REPLACE INTO quarantine (id, vehicle, sim_time, state, action, loss, reason) "
                             f"SELECT id, substr(CAST(vehicle AS TEXT), 1, {MAX_ID_LEN}), sim_time, substr(state, 1, {STATE_BYTES}), "
                             f"action, loss, 'malformed_row' FROM experience WHERE {bad}")
            self._db.execute(f"DELETE FROM experience WHERE {bad}")
            self.quarantined["malformed_row"] = self.quarantined.get("malformed_row", 0) + n

    def _trim_quarantine(self) -> None:
        """Keep the newest MAX_QUARANTINE quarantined rows (inside the caller's transaction)."""
        self._db.execute("DELETE FROM quarantine WHERE id NOT IN (SELECT id FROM quarantine ORDER BY id DESC LIMIT ?)",
                         (MAX_QUARANTINE,))

    def _quarantine_invalid(self, rows: list[tuple]) -> tuple[np.ndarray, np.ndarray]:
        """Move every row that is malformed or fails the bounds into ``quarantine`` (inside the caller's
        transaction); the states and actions of the rows kept, oldest first."""
        reasons: dict[int, str] = {}
        usable = []
        for r in rows:
            ok_types = isinstance(r[3], bytes) and len(r[3]) == STATE_BYTES and all(
                isinstance(v, (int, float)) for v in (r[2], r[4])) and (r[5] is None or isinstance(r[5], (int, float)))
            if ok_types:
                usable.append(r)
            else:
                reasons[r[0]] = "malformed_row"
        states = np.frombuffer(b"".join(r[3] for r in usable), dtype=STATE_DTYPE).reshape(-1, STATE_DIM)
        column = lambda i: np.array([np.nan if r[i] is None else r[i] for r in usable], dtype=np.float64)  # noqa: E731
        actions = column(4)
        if self.bounds is not None:
            problems = experience_row_problems(self.bounds, states, actions, column(2), column(5))
        else:  # no bounds: still never train on a non-finite row
            finite = np.isfinite(states).all(axis=1) & np.isfinite(actions) & np.isfinite(column(2))
            problems = np.where(finite, -1, 0)
        for r, p in zip(usable, problems):
            if p >= 0:
                reasons[r[0]] = ROW_REASONS[p]
        if reasons:
            bad = [(reason, rid) for rid, reason in reasons.items()]
            self._db.executemany("INSERT OR REPLACE INTO quarantine (id, vehicle, sim_time, state, action, loss, reason) "
                                 "SELECT id, vehicle, sim_time, state, action, loss, ? FROM experience WHERE id = ?", bad)
            self._db.executemany("DELETE FROM experience WHERE id = ?", [(rid,) for rid in reasons])
            for reason in reasons.values():
                self.quarantined[reason] = self.quarantined.get(reason, 0) + 1
        keep = problems < 0
        return states[keep], actions[keep].astype(np.float32)

    def close(self) -> None:
        with self._lock:
            self._db.close()

    def __enter__(self) -> "ExperienceStore":
        return self

    def __exit__(self, *exc: object) -> None:
        self.close()

    # ------------------------------------------------------------------------------------ writing

    def add(self, states: np.ndarray, actions: np.ndarray, sim_times: np.ndarray, vehicles: Sequence[str],
            losses: np.ndarray | None = None) -> None:
        """Store n experiences in one transaction; on input of the wrong shape or type, or not finite, raise
        ValueError and store nothing.

        The values' bounds are not checked again here: the rows a peer sends were held to them at receipt
        (the module's docstring). ``losses`` are the selection losses (π(s) − a)² the vehicles sent, NaN
        (or ``losses=None``) where there was none (no model yet); they are kept for analysis, not used for
        sampling.
        """
        states = np.asarray(states, dtype=np.float32)
        if states.ndim != 2 or states.shape[1] != STATE_DIM:
            raise ValueError(f"states must have shape (n, {STATE_DIM}), got {states.shape}")
        n = states.shape[0]
        if not np.isfinite(states).all():
            raise ValueError("states contain NaN or inf")
        actions = _column("actions", actions, n)
        if (np.abs(actions) > np.finfo(np.float32).max).any():  # finite here, inf in the float32 mirror
            raise ValueError("actions exceed the float32 range of the mirror")
        sim_times = _column("sim_times", sim_times, n)
        losses = np.full(n, np.nan) if losses is None else np.asarray(losses, dtype=np.float64)
        if losses.shape != (n,):
            raise ValueError(f"losses must have shape ({n},), got {losses.shape}")
        if np.isinf(losses).any() or (losses < 0).any():
            raise ValueError("losses must be non-negative and finite (NaN for none)")
        vehicles = list(vehicles)
        if len(vehicles) != n or not all(isinstance(v, str) and 0 < len(v) <= MAX_ID_LEN for v in vehicles):
            raise ValueError(f"vehicles must be {n} ids of 1 to {MAX_ID_LEN} characters, got {len(vehicles)} items")
        if n == 0:
            return
        blob = np.ascontiguousarray(states, dtype=STATE_DTYPE).tobytes()
        loss_values = [None if v != v else v for v in losses.tolist()]  # NaN (no loss) is stored as NULL
        rows = list(zip(vehicles, sim_times.tolist(), [blob[i:i + STATE_BYTES] for i in range(0, n * STATE_BYTES, STATE_BYTES)],
                        actions.tolist(), loss_values))
        with self._lock:
            with self._transaction():
                self._db.executemany(
                    "INSERT INTO experience (vehicle, sim_time, state, action, loss) VALUES (?, ?, ?, ?, ?)", rows)
                self._trim_db(self._n + n)  # the mirror's count is the table's: no count(*) scan per add
            self._append_mirror(states, actions.astype(np.float32))

    def _trim_db(self, count: int) -> None:
        """Delete the oldest rows beyond max_records of ``count`` stored (inside the caller's transaction)."""
        if count > self.max_records:
            self._db.execute("DELETE FROM experience WHERE id IN (SELECT id FROM experience ORDER BY id LIMIT ?)",
                             (count - self.max_records,))

    def _transaction(self) -> "_Transaction":
        return _Transaction(self._db)

    # ------------------------------------------------------------------------------------- mirror

    def _grow(self, needed: int) -> None:
        """Capacity for ``needed`` records (contiguous from slot 0), doubling, at most max_records."""
        capacity = len(self._actions)
        if needed <= capacity:
            return
        new_capacity = min(self.max_records, max(needed, 2 * capacity, 1024))
        states, actions = self._logical()
        self._states = np.empty((new_capacity, STATE_DIM), dtype=np.float32)
        self._actions = np.empty(new_capacity, dtype=np.float32)
        self._states[: self._n], self._actions[: self._n] = states, actions
        self._head = 0

    def _append_mirror(self, states: np.ndarray, actions: np.ndarray) -> None:
        states, actions = states[-self.max_records:], actions[-self.max_records:]
        k = len(actions)
        self._grow(min(self._n + k, self.max_records))
        capacity = len(self._actions)
        slots = (self._head + self._n + np.arange(k)) % capacity
        self._states[slots], self._actions[slots] = states, actions
        overflow = max(0, self._n + k - capacity)
        self._head = (self._head + overflow) % capacity
        self._n = min(self._n + k, capacity)

    def _slots(self, logical: np.ndarray) -> np.ndarray:
        return (self._head + logical) % max(len(self._actions), 1)

    def _logical(self) -> tuple[np.ndarray, np.ndarray]:
        slots = self._slots(np.arange(self._n))
        return self._states[slots], self._actions[slots]

    # ------------------------------------------------------------------------------------ reading

    def __len__(self) -> int:
        return self._n

    def disk_bytes(self) -> int:
        """Bytes of the store's SQLite files (database, write-ahead log, shared memory) on disk now."""
        total = 0
        for suffix in ("", "-wal", "-shm"):
            try:
                total += (self.path.parent / (self.path.name + suffix)).stat().st_size
            except OSError:
                pass
        return total

    @property
    def states(self) -> np.ndarray:
        """A copy of the stored states, oldest first, shape (n, 24)."""
        with self._lock:
            return self._logical()[0]

    @property
    def actions(self) -> np.ndarray:
        """A copy of the stored rule actions, oldest first, shape (n,)."""
        with self._lock:
            return self._logical()[1]

    def sample(self, rng: np.random.Generator, batch: int) -> tuple[np.ndarray, np.ndarray]:
        """A uniform batch with replacement: states (batch, 24) float32, actions (batch,) float32."""
        if batch < 1:
            raise ValueError(f"batch must be at least 1, got {batch}")
        with self._lock:
            if self._n == 0:
                raise ValueError("cannot sample from an empty experience store")
            slots = self._slots(rng.integers(0, self._n, size=batch))
            return self._states[slots], self._actions[slots]

    @property
    def total_added(self) -> int:
        """Experiences ever added, deleted ones included (AUTOINCREMENT's high-water mark, persisted)."""
        with self._lock:
            row = self._db.execute("SELECT seq FROM sqlite_sequence WHERE name = 'experience'").fetchone()
        return int(row[0]) if row else 0

    # ------------------------------------------------------------------------------------- meta

    def get_meta(self, key: str, default: Any = None, valid=None) -> Any:
        """A persisted value; ``default`` when absent, or when it is not JSON or ``valid(value)`` is false
        (then it is logged and counted in :attr:`quarantined` as ``meta:<key>``, and left for inspection)."""
        with self._lock:
            row = self._db.execute("SELECT value FROM meta WHERE key = ?", (key,)).fetchone()
        if row is None:
            return default
        try:
            value = json.loads(row[0])
            ok = valid is None or bool(valid(value))
        except (TypeError, ValueError):
            ok = False
        if not ok:
            log.warning("experience store %s: meta %r holds an unusable value %.80r; using %r", self.path, key, row[0], default)
            self.quarantined[f"meta:{key}"] = self.quarantined.get(f"meta:{key}", 0) + 1
            return default
        return value

    def set_meta(self, key: str, value: Any) -> None:
        """Persist a small JSON value (e.g. the trainer's gradient-step counter); ValueError if not JSON."""
        self.set_meta_many({key: value})

    def set_meta_many(self, values: dict[str, Any]) -> None:
        """Persist several small JSON values in one transaction; ValueError (and nothing written) if one is not JSON."""
        rows = []
        for key, value in values.items():
            try:
                rows.append((key, json.dumps(value, allow_nan=False)))
            except (TypeError, ValueError) as exc:
                raise ValueError(f"meta value for {key!r} is not JSON: {exc}") from None
        with self._lock, self._transaction():
            self._db.executemany("INSERT INTO meta (key, value) VALUES (?, ?) "
                                 "ON CONFLICT(key) DO UPDATE SET value = excluded.value", rows)


class _Transaction:
    """BEGIN … COMMIT, or ROLLBACK when the block raises."""

    def __init__(self, db: sqlite3.Connection) -> None:
        self._db = db

    def __enter__(self) -> None:
        self._db.execute("BEGIN IMMEDIATE")

    def __exit__(self, exc_type: object, *exc: object) -> None:
        self._db.execute("ROLLBACK" if exc_type else "COMMIT")
