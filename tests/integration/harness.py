"""Small, fast settings and helpers for tests that run the real tier processes over Zenoh on 127.0.0.1."""

from __future__ import annotations

import re
import time
from pathlib import Path

import numpy as np

from common.codec import wire_to_arrays

FAST = [
    "federation.local_steps=60",
    "federation.round_deadline_s=60",
    "learning.steps_per_sim_second=10",
    "learning.publish_every=20",
]


def arrays(weights) -> dict[str, np.ndarray]:
    return wire_to_arrays(weights)


def wait_for(predicate, timeout_s: float, what: str, poll_s: float = 0.1) -> None:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {timeout_s} s waiting for {what}")
        time.sleep(poll_s)


def log_events(path: Path, name: str) -> list[dict[str, str]]:
    """The key=value fields of every `name` event in a daemon's text log."""
    out = []
    for line in path.read_text().splitlines():
        if f" {name} " in line or line.endswith(f" {name}"):
            out.append(dict(re.findall(r"(\w+)=(\S+)", line.split(f" {name}", 1)[1])))
    return out
