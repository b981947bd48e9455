"""A daemon's health as a container engine asks for it: a file the daemon rewrites while its loop runs,
and what "ready" means for each role.

Docker runs a health check inside the container; asking the router (``ducf status``) would test the
network and, on the secured profile, the ACL rather than the daemon. So a daemon started with
``$DUCF_HEALTH_FILE`` set rewrites that file with its counters every ``WRITE_EVERY_S`` seconds, and
``ducf health`` (``deploy/health.py``) reads it: healthy when the file is fresh (the daemon is not
stuck) and the daemon is *ready* for its role:

- trainer: it takes part in the aggregator's run — since this process started it has accepted a
  round start or a global model of the run it is in (``in_run``; after the last round only the
  global model is left to say so);
- vehicle: it drives a model (an edge model, the cloud's global model or a model file);
- aggregator: it holds a run id (its checkpoint directory is readable and its session open).
"""

from __future__ import annotations

import logging
import os
import threading
import time
from pathlib import Path

from common.runtime import write_json

HEALTH_FILE_ENV = "DUCF_HEALTH_FILE"
WRITE_EVERY_S = 5.0
#: a health file older than this is a stuck daemon (three missed writes)
DEFAULT_MAX_AGE_S = 3 * WRITE_EVERY_S
MODEL_SOURCES = ("edge", "global", "file")

log = logging.getLogger("ducf.health")


def readiness_problem(stats: object, age_s: float, max_age_s: float = DEFAULT_MAX_AGE_S) -> str | None:
    """None when a daemon whose health file holds ``stats`` and is ``age_s`` old is healthy; else why not."""
    if not isinstance(stats, dict):
        return "the health file holds no counters"
    if age_s > max_age_s:
        return f"the health file is {age_s:.0f} s old (more than {max_age_s:g} s): the daemon's loop is stuck or gone"
    role = stats.get("role")
    if role == "trainer":
        return None if stats.get("in_run") is True else "not taking part in the aggregator's run yet"
    if role == "vehicle":
        return None if stats.get("model_source") in MODEL_SOURCES else "drives no model yet (rule only)"
    if role == "aggregator":
        return None if isinstance(stats.get("run_id"), str) else "no run id"
    return f"unknown role {role!r}"


class HealthWriter:
    """Rewrites ``path`` with ``stats()`` every ``every_s`` seconds on a daemon thread until ``close()``."""

    def __init__(self, path: str | Path, stats, every_s: float = WRITE_EVERY_S):
        self.path, self.stats, self.every_s = Path(path), stats, every_s
        # which process wrote it: a restarted container's daemon has the same pid in its namespace
        self.process = {"pid": os.getpid(), "started_at": time.time()}
        self._stop = threading.Event()
        self._thread = threading.Thread(target=self._loop, name="ducf-health", daemon=True)
        self._thread.start()

    def _loop(self) -> None:
        while True:
            try:
                write_json(self.path, {**self.stats(), **self.process})
            except Exception as exc:  # best effort: a failed write shows as a stale file
                log.debug("health file not written: %s", exc)
            if self._stop.wait(self.every_s):
                return

    def close(self) -> None:
        self._stop.set()
        try:
            self.path.unlink()  # a stopped daemon is not healthy
        except OSError:
            pass


def clear_health_file() -> None:
    """Remove what an earlier process left in ``$DUCF_HEALTH_FILE``: a container restarted after a crash
    keeps its files, and the dead process's last word must not pass for this one's."""
    path = os.environ.get(HEALTH_FILE_ENV)
    if path:
        try:
            Path(path).unlink()
        except OSError:
            pass


def start_health_writer(stats) -> HealthWriter | None:
    """A writer to ``$DUCF_HEALTH_FILE`` when that is set, else None."""
    path = os.environ.get(HEALTH_FILE_ENV)
    return HealthWriter(path, stats) if path else None


def file_age_s(path: Path) -> float:
    return max(0.0, time.time() - path.stat().st_mtime)
