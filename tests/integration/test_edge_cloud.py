"""`ducf up --topology edge-cloud`: a router per intersection site meshed with a cloud router, every tier
a real process, each site↔cloud TCP link through a byte-counting relay (all on 127.0.0.1, free ports)."""

from __future__ import annotations

import io
import json
import shutil
import socket
import subprocess
import threading
import time
from contextlib import redirect_stdout
from pathlib import Path

import pytest
import yaml
import zenoh

from common.zenoh_session import free_tcp_port
from deploy.launcher import run_up
from deploy.watcher import TrafficWatcher
from deploy.topology import ByteRelay
from tests.integration.harness import FAST, wait_for

pytestmark = [pytest.mark.integration, pytest.mark.slow]  # the full suite's process tests (README, "Run the tests")
SITES = {"A": 600.0, "B": 1800.0}
ROUNDS = 3
# FAST trains 60 steps a round on 6 simulated seconds of experience; 1 step per simulated second gives
# each round the default's 60 s (600 steps × 0.1 s), so experience and updates stand as in a default run.
SETTINGS = [*FAST, f"federation.rounds={ROUNDS}", "learning.steps_per_sim_second=1"]
DEPLOY = Path(__file__).resolve().parents[2] / "deploy"


@pytest.fixture(scope="module")
def run(tmp_path_factory):
    out = tmp_path_factory.mktemp("edge_cloud")
    watcher = TrafficWatcher()
    summary = run_up(list(SITES.items()), out, SETTINGS, evaluate_seconds=0, progress=False, watcher=watcher,
                     topology="edge-cloud")
    return summary, watcher, out


def test_every_round_completes_with_each_tier_on_its_own_router(run):
    summary, _, out = run
    assert summary["topology"] == "edge-cloud"
    assert summary["exit_codes"] == {"aggregator": 0, **{f"{r}-{x}": 0 for x in SITES for r in ("trainer", "vehicle")}}
    assert summary["rounds_completed"] == ROUNDS and [r["round"] for r in summary["rounds"]] == list(range(ROUNDS))
    routers = summary["routers"]
    assert set(routers) == {"cloud", "site-A", "site-B"}
    assert len({r["endpoint"] for r in routers.values()}) == 3
    assert all(r["endpoint"].startswith("tcp/127.0.0.1:") for r in routers.values())
    assert summary["endpoint"] == routers["cloud"]["endpoint"]
    for name in summary["tiers"]:  # each tier's start-up line names the router it connects to
        router = routers["cloud" if name == "aggregator" else f"site-{name.split('-')[1]}"]
        assert f'"connect": ["{router["endpoint"]}"]' in (out / "logs" / f"{name}.log").read_text(), name
    for x in SITES:
        s = summary["intersections"][x]
        assert s["train_steps"] >= ROUNDS * 60 and len(s["train_loss"]) == ROUNDS  # a retried round trains again
        assert s["uploaded"] > 0 and s["received_by_trainer"] == s["uploaded"], x  # nothing lost on the site router


def test_each_link_is_seen_on_the_router_it_crosses(run):
    summary, watcher, _ = run
    routers = summary["routers"]
    cloud = routers["cloud"]["links"]
    assert set(cloud) == {"ET->CA", "CA->ET"} and all(v["messages"] > 0 for v in cloud.values())
    assert cloud["ET->CA"]["messages"] >= ROUNDS * len(SITES)  # an update per site and round (more if one was retried)
    for x in SITES:
        site = routers[f"site-{x}"]["links"]
        assert set(site) <= {"VI->ET", "ET->VI", "VI->monitor"}, x
        assert site["VI->ET"]["messages"] > 0 and site["ET->VI"]["messages"] > 0, x
    # the watchers' key sets are disjoint: together they saw each message exactly once
    for link, total in summary["links"].items():
        assert sum(r["links"].get(link, {}).get("messages", 0) for r in routers.values()) == total["messages"], link
    # what the cloud router got from a site had to cross that site's link, and each round's start came back
    round_bytes = watcher.by_kind["round"][1]
    for x in SITES:
        e = summary["edge_cloud"][x]
        assert e["connections"] == 1 and e["refused_connections"] == 0, x
        assert e["update_bytes_at_cloud"] > 0 and e["site_to_cloud_bytes"] >= e["update_bytes_at_cloud"], (x, e)
        assert e["cloud_to_site_bytes"] >= round_bytes > 0, (x, e)


def test_experience_never_crosses_to_the_cloud(run):
    summary, _, _ = run
    assert "VI->ET" not in summary["routers"]["cloud"]["links"]
    for x in SITES:
        e = summary["edge_cloud"][x]
        assert e["experience_bytes_at_edge"] > 0
        assert e["site_to_cloud_bytes"] < 0.2 * e["experience_bytes_at_edge"], (x, e)
        # beyond the updates, only declarations, liveliness and keep-alives crossed: not experience
        assert e["site_to_cloud_bytes"] - e["update_bytes_at_cloud"] < 0.05 * e["experience_bytes_at_edge"], (x, e)
        assert e["site_to_cloud_per_experience_byte"] == round(e["site_to_cloud_bytes"] / e["experience_bytes_at_edge"], 4)


def test_summary_prints_the_per_router_and_per_link_tables(run, tmp_path):
    from deploy.commands import print_summary

    summary, _, out = run
    assert json.loads((out / "summary.json").read_text())["edge_cloud"] == summary["edge_cloud"]
    text = io.StringIO()
    with redirect_stdout(text):
        print_summary(summary, tmp_path)
    printed = text.getvalue()
    assert "traffic per router and link" in printed and "site <-> cloud links" in printed
    assert "site-A" in printed and "site-B" in printed
    assert str(summary["edge_cloud"]["A"]["site_to_cloud_bytes"]) in printed


def test_the_relay_counts_both_directions_is_bounded_and_stops():
    with socket.create_server(("127.0.0.1", 0)) as server:
        def echo():
            conn, _ = server.accept()
            with conn:
                while data := conn.recv(4096):
                    conn.sendall(data[: len(data) // 2])  # half back, so the two directions differ

        threading.Thread(target=echo, daemon=True).start()
        relay = ByteRelay(free_tcp_port(), server.getsockname()[1], max_connections=1)
        try:
            with socket.create_connection(("127.0.0.1", relay.port)) as client:
                client.sendall(b"x" * 10_000)
                received = 0
                while received < 5_000:
                    received += len(client.recv(65536))
                with socket.create_connection(("127.0.0.1", relay.port)) as extra:  # over the bound: closed at once
                    extra.settimeout(5)
                    assert extra.recv(1) == b""
                wait_for(lambda: relay.report()["site_to_cloud_bytes"] == 10_000, 5, "the relay to count")
        finally:
            relay.stop()
    assert relay.report() == {"site_to_cloud_bytes": 10_000, "cloud_to_site_bytes": 5_000, "connections": 1, "refused_connections": 1}
    assert not any(t.is_alive() for t in relay._threads)
    with pytest.raises(OSError):
        socket.create_connection(("127.0.0.1", relay.port), timeout=1)


def test_the_compose_site_router_command_meshes_with_a_cloud_zenohd():
    """deploy/docker-compose.yml's site router command (the multi-machine recipe: the site router dials the
    cloud router), run with the official zenohd on 127.0.0.1: a site's update reaches the cloud."""
    zenohd = shutil.which("zenohd")
    if zenohd is None:
        pytest.skip("zenohd is not on PATH (.ci/run adds ../shared/bin when it has it)")
    services = yaml.safe_load((DEPLOY / "docker-compose.yml").read_text())["services"]
    cloud_port, site_port = free_tcp_port(), free_tcp_port()
    local = {"/etc/zenoh/zenohd.json5": str(DEPLOY / "zenohd.json5"), "tcp/zenohd:7447": f"tcp/127.0.0.1:{cloud_port}"}

    def command(service: str, port: int) -> list[str]:
        return [zenohd, *(local.get(a, a) for a in services[service]["command"]), "-l", f"tcp/127.0.0.1:{port}"]

    # the site router first: it must keep retrying the cloud router until that one is up
    routers = [subprocess.Popen(command("zenohd-A", site_port), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL)]
    time.sleep(1.0)
    routers.append(subprocess.Popen(command("zenohd", cloud_port), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL))
    sessions = []
    try:
        for port in (site_port, cloud_port):
            conf = zenoh.Config()
            for key, value in (("mode", "client"), ("connect/endpoints", [f"tcp/127.0.0.1:{port}"]),
                               ("scouting/multicast/enabled", False), ("connect/timeout_ms", 10_000)):
                conf.insert_json5(key, json.dumps(value))
            sessions.append(zenoh.open(conf))
        site, cloud = sessions
        got = []
        cloud.declare_subscriber("ducf/cloud/update/A", lambda s: got.append(s.payload.to_bytes()))
        deadline = time.monotonic() + 20
        while not got and time.monotonic() < deadline:  # until the routers have meshed and the subscription spread
            site.put("ducf/cloud/update/A", b"update")
            time.sleep(0.2)
        assert got and got[0] == b"update"
    finally:
        for s in sessions:
            s.close()
        for r in routers:
            r.terminate()
        for r in routers:
            r.wait(10)
