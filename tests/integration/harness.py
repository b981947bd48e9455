"""Small, fast settings and helpers for tests that run the real tier processes over Zenoh on 127.0.0.1."""

from __future__ import annotations

import re
import shutil
import subprocess
import time
from pathlib import Path

import numpy as np
import pytest

from common.codec import wire_to_arrays
from deploy.secure_profile import client_overrides

FAST = [
    "federation.local_steps=60",
    "federation.round_deadline_s=60",
    "learning.steps_per_sim_second=10",
    "learning.publish_every=20",
]
MAKE_CERTS = Path(__file__).resolve().parents[2] / "deploy" / "make_certs.sh"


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


def make_certs(out: Path, *intersections: str) -> Path:
    """``deploy/make_certs.sh out X…`` (CA, router, aggregator, monitor, trainer-X, vehicle-X); skips without openssl."""
    if shutil.which("openssl") is None:
        pytest.skip("openssl is not installed: deploy/make_certs.sh needs it to make the test certificates")
    subprocess.run(["bash", str(MAKE_CERTS), str(out), *intersections], check=True, capture_output=True, timeout=60)
    return out


def tls_sets(cert_dir: Path, cn: str) -> list[str]:
    """``--set zenoh.tls_…`` arguments that give a daemon the identity ``cn`` from ``cert_dir``."""
    return [arg for item in client_overrides(cert_dir, cn) for arg in ("--set", item)]


def refused(stats: dict, kind: str) -> int:
    """Refusals of one message kind in a daemon's stats (its ``rejected`` counts are ``kind:reason``)."""
    return sum(n for label, n in stats.get("rejected", {}).items() if label.split(":", 1)[0] == kind)


def one_intersection(tmp_path: Path, *sets: str):
    """(Processes, endpoint) with a `ducf router`, the aggregator, trainer A and vehicle A started
    on a free loopback port, FAST settings plus `sets`, stores and checkpoints under tmp_path."""
    from common.zenoh_session import free_tcp_port
    from deploy.launcher import Processes

    endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
    procs = Processes(tmp_path, endpoint, [*FAST, *sets, f"store.path={tmp_path / 'store'}",
                                           f"federation.checkpoint_dir={tmp_path / 'ckpt'}"], None)
    procs.start("router", "router", "--listen", endpoint, daemon=False)
    procs.start("aggregator", "aggregator")
    procs.start("trainer-A", "trainer", "--intersection", "A", "--density", "1200")
    procs.start("vehicle-A", "vehicle", "--intersection", "A", "--density", "1200")
    return procs, endpoint
