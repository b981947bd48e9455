"""The tiers through the official Zenoh router, ``zenohd`` 1.10.2 (e.g. shared/bin/zenohd), on 127.0.0.1.

Each test starts zenohd as a subprocess the way the compose files do (``-c CONFIG
--adminspace-permissions none``), with a temporary copy of a committed router config
(``deploy/zenohd.json5`` or ``deploy/zenohd-secure.json5``) whose listen endpoint is rewritten to a
free port on 127.0.0.1 (and, for the secure one, whose certificate paths point at test certificates).
Skipped when ``zenohd`` is not on PATH.
"""

from __future__ import annotations

import json
import shutil
import signal
import socket
import subprocess
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path

import json5
import pytest
import zenoh

from common.config import ZenohParams
from common.zenoh_session import free_tcp_port, make_config
from deploy.launcher import Processes
from deploy.secure_profile import CONTAINER_CERT_DIR, trainer_cn, vehicle_cn
from tests.integration.harness import FAST, log_events, make_certs, tls_sets, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.timeout(120)]

DEPLOY = Path(__file__).resolve().parents[2] / "deploy"
NO_ADMIN = ("--adminspace-permissions", "none")  # what both compose files pass
INTERSECTIONS = {"A": "600", "B": "1800"}


def zenohd_exe() -> str:
    exe = shutil.which("zenohd")
    if exe is None:
        pytest.skip("zenohd not on PATH: put the official router (zenohd 1.10.2, e.g. shared/bin/zenohd) "
                    "on PATH to run these tests")
    return exe


def router_copy(src: Path, out: Path, endpoint: str, cert_dir: Path | None = None) -> Path:
    """``src`` written to ``out``, listening on ``endpoint`` only, certificates (if any) read from ``cert_dir``."""
    conf = json5.loads(src.read_text())
    conf["listen"]["endpoints"] = [endpoint]
    tls = conf.get("transport", {}).get("link", {}).get("tls", {})
    for key, value in tls.items():
        if isinstance(value, str) and value.startswith(CONTAINER_CERT_DIR + "/"):
            assert cert_dir is not None, f"{src.name} reads certificates: give a cert_dir"
            tls[key] = str(cert_dir / value.removeprefix(CONTAINER_CERT_DIR + "/"))
    out.write_text(json.dumps(conf, indent=2))
    return out


@contextmanager
def zenohd(config: Path, endpoint: str, log: Path, *flags: str) -> Iterator[subprocess.Popen]:
    """zenohd with ``config`` for the ``with`` block, once it accepts TCP connections on ``endpoint``."""
    exe = zenohd_exe()
    host, port = endpoint.split("/", 1)[1].rsplit(":", 1)
    with open(log, "ab") as out:
        router = subprocess.Popen([exe, "-c", str(config), *flags], stdout=out, stderr=subprocess.STDOUT)
    try:
        def listening() -> bool:
            assert router.poll() is None, f"zenohd exited with {router.returncode}: {log.read_text()[-2000:]}"
            try:
                socket.create_connection((host, int(port)), timeout=0.5).close()
                return True
            except OSError:
                return False

        wait_for(listening, 15, f"zenohd to listen on {endpoint}")
        yield router
    finally:
        router.send_signal(signal.SIGTERM)  # zenohd has no SIGTERM handler: it dies of it, at once
        try:
            router.wait(10)
        except subprocess.TimeoutExpired:
            router.kill()
            router.wait()


@pytest.mark.parametrize("profile", ["plain", "secure"])
def test_tiers_train_through_zenohd(profile, tmp_path):
    zenohd_exe()
    certs = make_certs(tmp_path / "certs", *INTERSECTIONS) if profile == "secure" else None
    source = DEPLOY / ("zenohd-secure.json5" if certs else "zenohd.json5")
    endpoint = f"{'tls' if certs else 'tcp'}/127.0.0.1:{free_tcp_port()}"
    config = router_copy(source, tmp_path / source.name, endpoint, certs)
    sets = [*FAST, "federation.rounds=2", f"federation.expected_trainers={len(INTERSECTIONS)}",
            "federation.linger=true",  # so the aggregator too is stopped by SIGTERM
            f"store.path={tmp_path / 'store'}", f"federation.checkpoint_dir={tmp_path / 'ckpt'}"]

    def identity(cn: str) -> list[str]:
        return tls_sets(certs, cn) if certs else []

    (tmp_path / "logs").mkdir()
    with zenohd(config, endpoint, tmp_path / "logs" / "zenohd.log", *NO_ADMIN) as router:
        procs = Processes(tmp_path, endpoint, sets, None)
        try:
            procs.start("aggregator", "aggregator", *identity("aggregator"))
            for x, density in INTERSECTIONS.items():
                procs.start(f"trainer-{x}", "trainer", "--intersection", x, "--density", density, *identity(trainer_cn(x)))
                procs.start(f"vehicle-{x}", "vehicle", "--intersection", x, "--density", density, *identity(vehicle_cn(x)))
            ca_log = tmp_path / "logs" / "aggregator.log"
            wait_for(lambda: log_events(ca_log, "lingering") or procs.tiers["aggregator"].process.poll() is not None,
                     90, "both rounds to be aggregated")
            assert procs.tiers["aggregator"].process.poll() is None, ca_log.read_text()[-3000:]
            assert router.poll() is None, "zenohd died during the run"
        finally:
            codes = procs.stop_all()
    assert codes == dict.fromkeys([*(f"{r}-{x}" for x in INTERSECTIONS for r in ("vehicle", "trainer")), "aggregator"], 0), codes
    rounds = procs.read_stats("aggregator")["rounds"]
    assert [r["round"] for r in rounds] == [0, 1]
    assert all(sorted(r["intersections"]) == sorted(INTERSECTIONS) for r in rounds), rounds
    for x in INTERSECTIONS:
        received = procs.read_stats(f"trainer-{x}")["received"]
        assert received > 0 and received == procs.read_stats(f"vehicle-{x}")["uploaded"], x


def _admin_replies(endpoint: str) -> tuple[list[str], str]:
    """Keys a plain client gets for ``@/**`` from others than itself, and the router's id."""
    params = ZenohParams(connect=(endpoint,))
    with zenoh.open(make_config(params, connect_timeout_s=5)) as session:
        (router_zid,) = session.info.routers_zid()
        # The client's own session answers for its own admin space (@/<its zid>/session/...): not the router's.
        own = f"@/{session.zid()}/"
        replies = [str(r.ok.key_expr) for r in session.get("@/**", timeout=3.0) if r.ok is not None]
    return [k for k in replies if not k.startswith(own)], str(router_zid)


def test_adminspace_is_closed_only_with_the_flag(tmp_path):
    zenohd_exe()
    answers = {}
    for name, flags in (("default", ()), ("none", NO_ADMIN)):
        endpoint = f"tcp/127.0.0.1:{free_tcp_port()}"
        config = router_copy(DEPLOY / "zenohd.json5", tmp_path / f"zenohd-{name}.json5", endpoint)
        with zenohd(config, endpoint, tmp_path / f"zenohd-{name}.log", *flags):
            answers[name] = _admin_replies(endpoint)
    # without the flag, zenohd serves its admin space read-only despite `adminspace: {enabled: false}`
    keys, router_zid = answers["default"]
    assert f"@/{router_zid}/router" in keys and f"@/{router_zid}/router/metrics" in keys, keys
    keys, _ = answers["none"]
    assert keys == [], f"zenohd --adminspace-permissions none still answered: {keys}"
