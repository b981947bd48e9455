"""The compose deployment on a real Docker engine, run with the commands the README and deploy/README give.

One plain deployment walks through a user's life with it (each step a test, in order): `up -d --build
--wait` returns with every service healthy; the lean image is lean and runs every command it ships;
a trainer's and a vehicle interactor's processes are killed with SIGKILL mid-run and Docker restarts
them without losing acknowledged experience; every round completes; `down` then `up` resumes the
aggregator from its checkpoint (same run id, no round repeated); `down -v` removes the state. Then the
secured profile trains over mutual TLS and refuses a client without a certificate.

The tests use their own compose project name (COMPOSE_PROJECT_NAME), so a user's `ducf` deployment on
the same engine is left alone. Where no Docker engine answers they skip, saying so, unless
DUCF_REQUIRE_DOCKER=1 (CI) makes that a failure. On a failure the report carries every service's logs.
"""

from __future__ import annotations

import json
import os
import signal
import subprocess
import time

import pytest

from deploy.compose_driver import ROOT, Deployment, compose_env, wait_for

PLAIN = ["-f", "deploy/docker-compose.yml"]
SECURE = ["-f", "deploy/docker-compose.yml", "-f", "deploy/docker-compose.secure.yml"]
ROUNDS = 10  # the plain deployment's: the paper's and the README's; ~7 s each here, so the kills land mid-run
SECURE_ROUNDS = 3
LEAN_GOAL_BYTES = 500 * 10**6
SITES = {"A": 300, "B": 900, "C": 1500, "D": 2100}
UP_TIMEOUT_S = 1500  # a first build downloads torch with its CUDA libraries

pytestmark = [pytest.mark.docker, pytest.mark.integration]


def aggregator_rounds(d: Deployment) -> int:
    stats = d.health_file("aggregator") or {}
    return int(stats.get("next_round", 0))


@pytest.fixture(scope="module")
def plain(docker_engine, tmp_path_factory):
    d = Deployment(PLAIN, compose_env(tmp_path_factory.mktemp("compose"), f"[federation]\nrounds = {ROUNDS}\n", "ducftest"))
    yield d
    d.compose("down", "-v", "--remove-orphans", timeout=300, check=False)


# ------------------------------------------------------------------------------------- plain profile

def test_up_wait_returns_with_every_service_healthy(plain):
    started = time.monotonic()
    plain.compose("up", "-d", "--build", "--wait", "--wait-timeout", "600", timeout=UP_TIMEOUT_S)
    print(f"up -d --build --wait: {time.monotonic() - started:.0f} s")
    states = plain.states()
    assert len(states) == 14, sorted(states)
    for service, row in states.items():
        assert row["State"] == "running" and row.get("Health") == "healthy", (service, row["State"], row.get("Health"))
    # healthy means something: every trainer is in the aggregator's run, every vehicle drives a model
    aggregator = plain.health_file("aggregator")
    run_id = aggregator["run_id"]
    assert not any(":unsigned" in k or ":bad_signature" in k for k in aggregator["rejected"]), aggregator["rejected"]
    for x in SITES:
        trainer, vehicle = plain.health_file(f"trainer-{x}"), plain.health_file(f"vehicle-{x}")
        assert trainer["in_run"] and trainer["run_id"] == run_id, x
        assert vehicle["model_source"] in ("edge", "global"), x


def test_sigkilled_trainer_and_vehicle_are_restarted_and_lose_no_experience(plain):
    wait_for(lambda: aggregator_rounds(plain) >= 1, 300, "round 0 to complete")
    before = wait_for(lambda: plain.total_added("B"), 60, "trainer-B's store")
    killed_in_round = aggregator_rounds(plain)
    assert killed_in_round < ROUNDS - 1, f"the run is nearly over (round {killed_in_round}): the kills would not be mid-run"
    restarts = {s: int(plain.inspect(s, "{{.RestartCount}}")) for s in ("trainer-B", "vehicle-C")}
    started = {s: plain.health_file(s)["started_at"] for s in restarts}
    clock_before = plain.health_file("vehicle-C")["sim_clock"]
    for service in ("trainer-B", "vehicle-C"):
        os.kill(plain.daemon_host_pid(service), signal.SIGKILL)  # a crash, not `docker stop`
    for service in restarts:
        wait_for(lambda s=service: int(plain.inspect(s, "{{.RestartCount}}")) > restarts[s]
                 and plain.inspect(s, "{{.State.Status}}") == "running", 120, f"Docker to restart {service}")
    after = wait_for(lambda: plain.total_added("B"), 120, "trainer-B's store after the restart")
    assert after >= before, f"trainer-B's store went from {before} to {after} experiences ever added"

    def new_process(service: str, ready) -> dict | None:
        stats = plain.health_file(service)
        return stats if stats and stats["started_at"] != started[service] and ready(stats) else None

    trainer = wait_for(lambda: new_process("trainer-B", lambda st: st["in_run"]), 300, "the new trainer-B to rejoin the run")
    assert trainer["stored"] > 0, "the restarted trainer opened an empty store"  # its rows count at start
    # the restarted vehicle interactor resumes its clock where its trainer's training stands, not at 0
    vehicle = wait_for(lambda: new_process("vehicle-C", lambda st: st["model_source"] is not None), 300,
                       "the new vehicle-C to drive a model")
    assert vehicle["sim_clock"] > 0 and clock_before > 0
    print(f"killed in round {killed_in_round}; trainer-B: {before} -> {after} experiences ever added across the SIGKILL; restarts "
          f"{ {s: plain.inspect(s, '{{.RestartCount}}') for s in restarts} }")


def test_every_round_completes(plain):
    wait_for(lambda: aggregator_rounds(plain) >= ROUNDS, 900, f"all {ROUNDS} rounds")
    stats = plain.health_file("aggregator")
    rounds = [r["round"] for r in stats["rounds"]]
    assert sorted(set(rounds)) == list(range(ROUNDS)), rounds
    # the restarted trainer took part again: the last round aggregated every site's update
    assert sorted(stats["rounds"][-1]["intersections"]) == sorted(SITES), stats["rounds"][-1]
    status = subprocess.run(["ducf", "status", "--connect", "tcp/127.0.0.1:7447", "--json", "--timeout", "5"], capture_output=True,
                            text=True, timeout=120)
    assert status.returncode == 0, status.stderr
    rows = json.loads(status.stdout)
    assert {(r["role"], r["id"]) for r in rows} >= {("aggregator", "cloud"), *((role, x) for x in SITES for role in ("trainer", "vehicle"))}


def test_each_image_is_built_once_and_the_lean_one_is_lean(plain):
    sizes = {}
    for image in ("ducf-lean:local", "ducf-trainer:local"):
        out = subprocess.run(["docker", "image", "inspect", "-f", "{{.Size}}", image], capture_output=True, text=True, timeout=30, check=True)
        sizes[image] = int(out.stdout.strip())
    print(f"image sizes: {sizes}")
    assert sizes["ducf-lean:local"] <= LEAN_GOAL_BYTES, f"lean image {sizes['ducf-lean:local'] / 1e6:.0f} MB > 500 MB"
    containers = {service: plain.inspect(service, "{{.Image}}") for service in plain.states() if not service.startswith("zenohd")}
    image_ids = {image: subprocess.run(["docker", "image", "inspect", "-f", "{{.Id}}", image], capture_output=True, text=True,
                                       check=True).stdout.strip() for image in sizes}
    for service, image_id in containers.items():
        want = "ducf-trainer:local" if service.startswith("trainer-") else "ducf-lean:local"
        assert image_id == image_ids[want], f"{service} runs {image_id}, not {want}"


@pytest.mark.parametrize("image", ["ducf-lean:local", "ducf-trainer:local"])
def test_every_image_runs_every_command_it_ships(docker_engine, image):
    def run(*argv: str) -> subprocess.CompletedProcess:
        return subprocess.run(["docker", "run", "--rm", "--network", "none", image, *argv], capture_output=True, text=True, timeout=180)

    help_text = run("ducf", "--help")
    assert help_text.returncode == 0, help_text.stderr
    lean = image == "ducf-lean:local"
    shipped = {"sim", "vehicle", "aggregator", "router", "status", "health", "keys", "chaos", "eval"} | (set() if lean else {"up", "trainer", "experiment"})
    listed = {name for name in shipped | {"up", "trainer", "experiment"} if f" {name} " in help_text.stdout}
    assert listed == shipped, f"{image} lists {sorted(listed)}"
    # every shipped command starts (its module imports, its options parse) in one container
    probe = "; ".join(f"ducf {name} --help > /dev/null || exit 1" for name in sorted(shipped))
    r = run("sh", "-c", probe)
    assert r.returncode == 0, r.stderr[-3000:]
    if lean:
        refused = run("ducf", "trainer", "--intersection", "A", "--density", "300")
        assert refused.returncode == 2 and "torch" in refused.stderr, refused.stderr
        no_torch = run("python", "-c", "import importlib.util, sys; sys.exit(importlib.util.find_spec('torch') is not None)")
        assert no_torch.returncode == 0, "the lean image has torch"
    else:
        dry = subprocess.run(["docker", "run", "--rm", "--network", "none", "-e", "DUCF_DRY_RUN=1", image, "ducf", "trainer",
                              "--intersection", "A", "--density", "300"], capture_output=True, text=True, timeout=180)
        assert dry.returncode == 0 and "dry_run" in dry.stderr, dry.stderr[-2000:]


def test_down_then_up_resumes_from_the_checkpoint(plain):
    before = plain.health_file("aggregator")
    plain.compose("down", timeout=300)
    assert not plain.states()
    plain.compose("up", "-d", "--wait", "--wait-timeout", "600", timeout=900)
    after = wait_for(lambda: plain.health_file("aggregator"), 120, "the aggregator's health file")
    assert after["run_id"] == before["run_id"]
    assert after["resumed_from"] == ROUNDS - 1 and after["next_round"] == ROUNDS
    time.sleep(10)
    assert plain.health_file("aggregator")["rounds"] == [], "a resumed aggregator repeated a round"
    for x in SITES:
        assert plain.health_file(f"trainer-{x}")["run_id"] == before["run_id"], x


def test_down_v_removes_the_state(plain):
    project = plain.env["COMPOSE_PROJECT_NAME"]
    plain.compose("down", "-v", timeout=300)
    left = subprocess.run(["docker", "volume", "ls", "-q", "--filter", f"label=com.docker.compose.project={project}"],
                          capture_output=True, text=True, timeout=30, check=True).stdout.split()
    assert left == [], left


# ------------------------------------------------------------------------------------ secured profile

@pytest.fixture(scope="module")
def secure(docker_engine, tmp_path_factory):
    tmp = tmp_path_factory.mktemp("secure")
    certs = tmp / "certs"
    subprocess.run(["bash", "deploy/make_certs.sh", str(certs)], cwd=ROOT, check=True, capture_output=True, timeout=120)
    d = Deployment(SECURE, compose_env(tmp, f"[federation]\nrounds = {SECURE_ROUNDS}\n", "ducftest", DUCF_CERTS=str(certs)))
    yield d
    d.compose("down", "-v", "--remove-orphans", timeout=300, check=False)


def test_secured_profile_trains_over_mutual_tls(secure):
    secure.compose("up", "-d", "--build", "--wait", "--wait-timeout", "600", timeout=UP_TIMEOUT_S)
    states = secure.states()
    assert not any(s.startswith("zenohd-") for s in states), "the secured profile is single-router"
    assert all(row.get("Health") == "healthy" for s, row in states.items()), {s: row.get("Health") for s, row in states.items()}
    wait_for(lambda: aggregator_rounds(secure) >= SECURE_ROUNDS, 900, f"all {SECURE_ROUNDS} rounds over TLS")


def test_secured_router_refuses_a_client_without_a_certificate(secure):
    network = f"{secure.env['COMPOSE_PROJECT_NAME']}_cloud"
    certs = secure.env["DUCF_CERTS"]
    base = ["docker", "run", "--rm", "--network", network, "-v", f"{certs}/ca.pem:/certs/ca.pem:ro", "ducf-lean:local",
            "ducf", "status", "--timeout", "5", "--expect", "aggregator/cloud"]
    plain_tcp = subprocess.run(base + ["--connect", "tcp/zenohd:7447"], capture_output=True, text=True, timeout=120)
    assert plain_tcp.returncode != 0, "the secured router accepted a plain TCP client"
    no_cert = subprocess.run(base + ["--connect", "tls/zenohd:7447", "--set", "zenoh.tls_root_ca=/certs/ca.pem"],
                             capture_output=True, text=True, timeout=120)
    assert no_cert.returncode != 0, "the secured router accepted a TLS client without a certificate"
