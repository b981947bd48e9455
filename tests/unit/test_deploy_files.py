"""deploy/: the compose files, the Dockerfile, the router configs and the TOML example agree with
each other, with the README and with the code (no Docker engine needed: files are only parsed)."""

from __future__ import annotations

import importlib.metadata
import json
import re
import subprocess
import tomllib
from pathlib import Path

import json5
import pytest
import yaml
import zenoh

from common import keys
from common.config import load_config
from deploy import secure_profile as sp

ROOT = Path(__file__).resolve().parents[2]
DEPLOY = ROOT / "deploy"
COMPOSE = DEPLOY / "docker-compose.yml"
SECURE_COMPOSE = DEPLOY / "docker-compose.secure.yml"
DENSITIES = {"A": 300, "B": 900, "C": 1500, "D": 2100}
DUCF_SERVICES = {"aggregator", *(f"{role}-{x}" for x in DENSITIES for role in ("trainer", "vehicle"))}
CLOUD_ROUTER = "zenohd"  # the aggregator's router; every site router connects to it
SITE_ROUTERS = {f"zenohd-{x}" for x in DENSITIES}
ROUTERS = {CLOUD_ROUTER, *SITE_ROUTERS}
MONITORING = {"prometheus"}  # the `monitoring` profile only
PROMETHEUS_CONFIG = DEPLOY / "prometheus.yml"


def router_of(service: str) -> str:
    """The router a DUCF service connects to: its site's (trainer-X, vehicle-X), else the cloud one."""
    return f"zenohd-{service.split('-', 1)[1]}" if "-" in service else CLOUD_ROUTER


class ComposeLoader(yaml.SafeLoader):
    """YAML with compose's merge tags: ``!override`` and ``!reset`` replace what the base file says."""


ComposeLoader.add_constructor("!override", lambda loader, node: loader.construct_mapping(node, deep=True)
                              if isinstance(node, yaml.MappingNode) else loader.construct_sequence(node, deep=True))
ComposeLoader.add_constructor("!reset", lambda loader, node: None)


def load_compose(path: Path = COMPOSE) -> dict:
    return yaml.load(path.read_text(), Loader=ComposeLoader)


def compose_commands(path: Path = COMPOSE) -> dict[str, list[str]]:
    """Every DUCF service's command as an argv list (``ducf …``), by service name.

    The router's command (arguments to the zenohd image's entrypoint) is not ours and is left out.
    """
    out = {}
    for name, service in load_compose(path)["services"].items():
        command = service.get("command")
        if isinstance(command, str):
            raise AssertionError(f"{path.name}: service {name}: write the command as an argv list, not a string")
        if command and command[0] == "ducf":
            assert all(isinstance(a, str) for a in command), f"{name}: every argument must be a string: {command}"
            out[name] = list(command)
    return out


def compose_healthchecks(path: Path = COMPOSE) -> dict[str, list[str]]:
    """Every DUCF service's health check as an argv list (its ``CMD`` form, ``CMD`` dropped)."""
    out = {}
    for name, service in load_compose(path)["services"].items():
        test = service.get("healthcheck", {}).get("test")
        if test and test[0] == "CMD" and test[1] == "ducf":
            out[name] = list(test[1:])
    return out


def option(argv: list[str], name: str) -> str:
    assert name in argv, f"{name} missing from {argv}"
    return argv[argv.index(name) + 1]


def sets(argv: list[str]) -> dict[str, str]:
    return dict(argv[i + 1].split("=", 1) for i, a in enumerate(argv) if a == "--set")


def mounts(service: dict) -> dict[str, str]:
    """Container path → source of a service's short-syntax volumes (without :ro)."""
    out = {}
    for v in service.get("volumes", []):
        match = re.fullmatch(r"((?:\$\{[^}]*\}|[^:$])+):([^:]+)(?::(?:ro|rw))?", v)
        assert match, f"cannot read the volume {v!r}"
        out[match[2]] = match[1]
    return out


# ------------------------------------------------------------------------------ docker-compose.yml

def test_compose_has_every_service_with_restart_and_healthcheck():
    services = load_compose()["services"]
    assert set(services) == DUCF_SERVICES | ROUTERS | MONITORING
    for name, service in services.items():
        assert service.get("restart") == "unless-stopped", name
        test = service.get("healthcheck", {}).get("test")
        assert test and test[0] in ("CMD", "CMD-SHELL"), f"{name} has no health check"


@pytest.mark.parametrize("name", sorted(ROUTERS))
def test_router_is_the_pinned_official_image_with_our_config(name):
    router = load_compose()["services"][name]
    assert router["image"] == f"eclipse/zenoh:{importlib.metadata.version('eclipse-zenoh')}"
    config_path = option(router["command"], "-c")
    assert mounts(router)[config_path] == "./zenohd.json5"
    assert all(str(p).startswith("127.0.0.1:") for p in router.get("ports", [])), "publish a router on loopback only"
    assert "7447" in " ".join(router["healthcheck"]["test"])


def test_site_routers_connect_to_the_cloud_router():
    """The edge/cloud shape: each site router dials the cloud router, which listens (and is the one on the host)."""
    services = load_compose()["services"]
    cloud = services[CLOUD_ROUTER]
    assert "--connect" not in cloud["command"] and "-e" not in cloud["command"]
    assert any(p.endswith(":7447") for p in cloud["ports"])
    for name in SITE_ROUTERS:
        assert option(services[name]["command"], "--connect") == f"tcp/{CLOUD_ROUTER}:7447", name
        assert not services[name].get("ports"), f"{name}: only the cloud router is published on the host"


LEAN_IMAGE, TRAINER_IMAGE = "ducf-lean:local", "ducf-trainer:local"


def image_of(service: str) -> str:
    return TRAINER_IMAGE if service.startswith("trainer-") else LEAN_IMAGE


def test_two_images_each_built_by_one_service():
    """The lean image (no torch) for vehicles and the aggregator, the trainer image for trainers; one
    service per image builds it, the others only name it and never pull it (no registry has it)."""
    services = load_compose()["services"]
    builders = {}
    for name in DUCF_SERVICES:
        s = services[name]
        assert s["image"] == image_of(name), name
        assert s.get("pull_policy") == "never", name
        if "build" in s:
            assert s["image"] not in builders, f"{s['image']} is built by {builders.get(s['image'])} and {name}"
            builders[s["image"]] = name
            target = "trainer" if s["image"] == TRAINER_IMAGE else "lean"
            assert s["build"] == {"context": "..", "dockerfile": "deploy/Dockerfile", "target": target}, name
    assert set(builders) == {LEAN_IMAGE, TRAINER_IMAGE}
    stages = re.findall(r"^FROM \S+ AS (\w+)$", (DEPLOY / "Dockerfile").read_text(), flags=re.M)
    assert stages == ["base", "lean", "trainer"]


def test_ducf_services_share_environment_config_and_start_after_their_router():
    services = load_compose()["services"]
    for name in DUCF_SERVICES:
        s = services[name]
        assert s["environment"]["DUCF_CONNECT"] == f"tcp/{router_of(name)}:7447", name
        assert s["environment"]["DUCF_CONFIG"] == "/config/ducf.toml", name
        assert mounts(s)["/config/ducf.toml"] == "${DUCF_TOML:-./ducf.toml}", name
        assert s["depends_on"] == {router_of(name): {"condition": "service_healthy"}}, name


def test_commands_run_each_tier_with_its_intersection_and_density():
    commands = compose_commands()
    assert set(commands) == DUCF_SERVICES
    assert commands["aggregator"][:2] == ["ducf", "aggregator"]
    for x, density in DENSITIES.items():
        for role in ("trainer", "vehicle"):
            argv = commands[f"{role}-{x}"]
            assert argv[:2] == ["ducf", role]
            assert option(argv, "--intersection") == x and float(option(argv, "--density")) == density
    for argv in commands.values():
        assert "--log-json" in argv
        load_config(None, [f"{k}={v}" for k, v in sets(argv).items()])  # every --set is a valid config value


def test_state_lives_on_named_volumes():
    compose = load_compose()
    services, declared = compose["services"], set(compose["volumes"])
    commands = compose_commands()
    used = []
    for name, key in [("aggregator", "federation.checkpoint_dir"), *((f"trainer-{x}", "store.path") for x in DENSITIES)]:
        path = sets(commands[name])[key]
        volume = [src for target, src in mounts(services[name]).items() if path == target or path.startswith(target + "/")]
        assert len(volume) == 1 and volume[0] in declared, f"{name}: {key}={path} is not on a named volume"
        used.append(volume[0])
    assert len(set(used)) == len(used), f"each trainer and the aggregator need a volume of their own: {used}"


def test_healthchecks_read_each_daemons_health_file():
    checks = compose_healthchecks()
    assert set(checks) == DUCF_SERVICES
    services = load_compose()["services"]
    for name, argv in checks.items():
        assert argv == ["ducf", "health"], name
        hc = services[name]["healthcheck"]
        assert hc["start_period"] and hc["retries"] >= 1, name
    # the images set DUCF_HEALTH_FILE, which the daemons write and `ducf health` reads
    assert "DUCF_HEALTH_FILE=/tmp/ducf-health.json" in (DEPLOY / "Dockerfile").read_text()


def test_compose_commands_are_argv_lists():
    for path in (COMPOSE, SECURE_COMPOSE):
        for name, argv in compose_commands(path).items():
            assert argv[0] == "ducf" and all(isinstance(a, str) and a for a in argv), (path.name, name)


# ---------------------------------------------------------------------- docker-compose.secure.yml

def test_secure_override_adds_tls_to_every_command():
    base, secure = load_compose()["services"], load_compose(SECURE_COMPOSE)["services"]
    assert set(secure) == set(base) - MONITORING  # Prometheus scrapes plain HTTP on the container networks either way
    base_cmds, secure_cmds = compose_commands(), compose_commands(SECURE_COMPOSE)
    assert compose_healthchecks(SECURE_COMPOSE) == {}, "the health file needs no TLS: keep the base health checks"
    for name in DUCF_SERVICES:
        tls = [a for o in sp.client_overrides(sp.CONTAINER_CERT_DIR, name) for a in ("--set", o)]
        assert secure_cmds[name] == base_cmds[name] + tls, f"{name}: the secure command drifted from the base one"
        # single-router: every service, a site's too, connects to the cloud router over TLS
        assert secure[name]["environment"]["DUCF_CONNECT"] == "tls/zenohd:7447"
        certs = mounts(secure[name])
        assert set(certs) == {f"/certs/{f}" for f in ("ca.pem", f"{name}.pem", f"{name}.key")}, \
            f"{name} must mount only the CA and its own certificate and key"
        assert all(v.endswith(":ro") for v in secure[name]["volumes"])


def test_secure_override_turns_the_plain_site_routers_off():
    """The secured profile stays single-router: no plain router runs beside the TLS one, and nothing
    depends on one (compose refuses a dependency on a service its profiles leave out)."""
    base, secure = load_compose()["services"], load_compose(SECURE_COMPOSE)["services"]
    for name in SITE_ROUTERS:
        assert secure[name].get("profiles"), f"{name} would run, plain, under the secured profile"
    raw = SECURE_COMPOSE.read_text()
    for name in DUCF_SERVICES:
        # the override's depends_on replaces (!override) the base file's, which names the site router
        deps = set(secure[name]["depends_on"]) if name != "aggregator" else set(base[name]["depends_on"])
        assert not deps & SITE_ROUTERS, name
        if name != "aggregator":
            assert re.search(rf"\n  {name}:\n(    .*\n)*?    depends_on: !override\n", raw), name


def test_secure_override_switches_the_router_config():
    router = load_compose(SECURE_COMPOSE)["services"]["zenohd"]
    m = mounts(router)
    assert m[option(router["command"], "-c")] == "./zenohd-secure.json5"
    assert {t for t in m if t.startswith("/certs/")} == {"/certs/ca.pem", "/certs/router.pem", "/certs/router.key"}


@pytest.mark.parametrize("compose", [COMPOSE, SECURE_COMPOSE], ids=["plain", "secure"])
def test_router_command_closes_the_admin_space(compose):
    """zenohd opens its admin space read-only whatever the config file says, unless told otherwise."""
    services = load_compose(compose)["services"]
    routers = [name for name in services if name in ROUTERS and "command" in services[name]]
    assert CLOUD_ROUTER in routers and (compose != COMPOSE or set(routers) == ROUTERS)
    for name in routers:
        command = services[name]["command"]
        assert option(command, "--adminspace-permissions") == "none", f"{compose.name}: {name}: {command}"


# ------------------------------------------------------------------------------ router configs

@pytest.mark.parametrize("name", ["zenohd.json5", "zenohd-secure.json5"])
def test_router_configs_parse(name):
    path = DEPLOY / name
    conf = json5.loads(path.read_text())
    assert conf["mode"] == "router"
    assert conf["scouting"]["multicast"]["enabled"] is False
    assert conf["transport"]["shared_memory"]["enabled"] is False
    zenoh.Config.from_file(str(path))  # zenoh's own parser: unknown keys or bad values raise


def test_plain_router_listens_on_tcp_7447():
    conf = json5.loads((DEPLOY / "zenohd.json5").read_text())
    assert conf["listen"]["endpoints"] == ["tcp/[::]:7447"]


def test_committed_secure_router_config_is_the_generated_one():
    committed = (DEPLOY / "zenohd-secure.json5").read_text()
    assert committed == sp.compose_secure_router_text(), \
        "deploy/zenohd-secure.json5 is stale: run python -m deploy.secure_profile --write deploy/zenohd-secure.json5"
    assert json5.loads(committed) == sp.write_secure_router_config("/certs", "tls/[::]:7447", sp.COMPOSE_INTERSECTIONS)


def test_secure_router_is_tls_only_mutual_and_default_deny():
    conf = sp.write_secure_router_config("/certs", "tls/[::]:7447", ["A"])
    tls = conf["transport"]["link"]["tls"]
    assert conf["transport"]["link"]["protocols"] == ["tls"] and tls["enable_mtls"] is True
    assert tls["root_ca_certificate"] == "/certs/ca.pem"
    assert (tls["listen_certificate"], tls["listen_private_key"]) == ("/certs/router.pem", "/certs/router.key")
    acl = conf["access_control"]
    assert acl["enabled"] is True and acl["default_permission"] == "deny"
    assert all(r["permission"] == "allow" for r in acl["rules"])
    with pytest.raises(ValueError, match="TLS only"):
        sp.write_secure_router_config("/certs", "tcp/[::]:7447", ["A"])


def _ingress_puts(acl: dict) -> dict[str, set[str]]:
    """Common name → key expressions it may put (ingress put rules of its policy)."""
    rules = {r["id"]: r for r in acl["rules"]}
    out = {}
    for policy in acl["policies"]:
        (subject,) = policy["subjects"]
        cns = next(s["cert_common_names"] for s in acl["subjects"] if s["id"] == subject)
        for cn in cns:
            out[cn] = {k for rid in policy["rules"] for k in rules[rid]["key_exprs"]
                       if "put" in rules[rid]["messages"] and rules[rid]["flows"] == ["ingress"]}
    return out


def test_acl_rights_by_role():
    acl = sp.access_control(sp.COMPOSE_INTERSECTIONS)
    puts = _ingress_puts(acl)
    expected_cns = {"aggregator", "monitor", *(f"{r}-{x}" for x in sp.COMPOSE_INTERSECTIONS for r in ("trainer", "vehicle"))}
    assert set(puts) == expected_cns
    for cn, allowed in puts.items():
        may_publish_cloud = {keys.CLOUD_ROUND, keys.cloud_model()} & allowed
        assert bool(may_publish_cloud) == (cn == "aggregator"), f"{cn} may put {may_publish_cloud}"
    assert puts["monitor"] == set()
    for x in sp.COMPOSE_INTERSECTIONS:
        assert puts[f"vehicle-{x}"] == {keys.experience_all(x), keys.experience_batch(x), keys.edge_clock(x), keys.edge_metrics(x),
                                        keys.snapshot(x)}
        assert puts[f"trainer-{x}"] == {keys.edge_model(x), keys.edge_threshold(x), keys.cloud_update(x)}
    for r in acl["rules"]:
        for k in r["key_exprs"]:
            zenoh.KeyExpr(k)  # canonical key expressions only
            assert k.startswith(f"{keys.PREFIX}/"), r["id"]


def test_grants_refuse_bad_intersections():
    for bad in ([], ["A", "A"], ["A/B"], ["*"]):
        with pytest.raises(ValueError):
            sp.role_grants(bad)


def test_client_tls_config_keys():
    conf = zenoh.Config()
    for key, value in sp.client_tls_config("/certs", "vehicle-A").items():
        conf.insert_json5(key, json.dumps(value))  # each key exists in zenoh's config
    assert sp.client_tls_config("/certs", "vehicle-A") == {
        "transport/link/tls/root_ca_certificate": "/certs/ca.pem",
        "transport/link/tls/connect_certificate": "/certs/vehicle-A.pem",
        "transport/link/tls/connect_private_key": "/certs/vehicle-A.key",
        "transport/link/tls/enable_mtls": True,  # without it a client presents no certificate
    }


def test_secure_profile_cli_writes_the_file(tmp_path):
    out = tmp_path / "secure.json5"
    assert sp.main(["--write", str(out)]) == 0
    assert out.read_text() == sp.compose_secure_router_text()


# ------------------------------------------------------------------------------ Dockerfile, README

def _dockerfile() -> list[str]:
    return [line.strip() for line in (DEPLOY / "Dockerfile").read_text().splitlines()]


def test_dockerfile_base_and_what_it_copies():
    lines = _dockerfile()
    assert "FROM python:3.11-slim AS base" in lines and "FROM base AS lean" in lines and "FROM base AS trainer" in lines
    lean = lines[lines.index("FROM base AS lean"): lines.index("FROM base AS trainer")]
    assert not any(line.startswith("COPY") and ("edge_trainer" in line or "experiments" in line) for line in lean), \
        "the lean image carries no trainer and no experiments"
    copies = [line for line in lines if line.startswith("COPY")]
    assert not any(re.match(r"COPY (\.|deploy/?) ", c) for c in copies), "never copy deploy/ whole: deploy/certs holds keys"


def test_dockerfile_installs_with_the_readme_line():
    """The trainer image, which has everything, installs the package with the README's line; the lean one
    the same package without its dependencies (installed before, from pyproject.toml less torch)."""
    runs = [line.removeprefix("RUN ").strip() for line in _dockerfile() if line.startswith("RUN pip install .")]
    assert len(runs) == 1, f"one pip install line in the Dockerfile, got {runs}"
    assert any(line.startswith("RUN pip install --no-deps .") for line in _dockerfile())
    readme = ROOT / "README.md"
    if not readme.exists():
        pytest.skip("README.md does not exist yet: cannot compare its install line with the Dockerfile's")
    # command lines, split at && (the README chains `pip install . && ducf up`)
    candidates = {re.sub(r"^\$\s*", "", part.strip()) for line in readme.read_text().splitlines() for part in line.split("&&")}
    running = {c for c in candidates if c.startswith("pip install") and "-e" not in c.split() and "[" not in c}
    if not running:
        pytest.skip("README.md has no running install line (`pip install .`) yet")
    assert runs[0] in running, f"Dockerfile installs with {runs[0]!r}, README.md says {sorted(running)}"


# ------------------------------------------------------------------------------ the rest

def test_example_toml_loads_and_its_commented_keys_are_valid(tmp_path):
    text = (DEPLOY / "ducf.toml").read_text()
    load_config(DEPLOY / "ducf.toml")
    uncommented = re.sub(r"^# (\w+ = \S+)(\s+#.*)?$", r"\1", text, flags=re.M)
    assert uncommented != text
    (tmp_path / "all.toml").write_text(uncommented)
    tomllib.loads(uncommented)
    load_config(tmp_path / "all.toml")


def test_certificates_are_git_ignored_and_the_script_is_sound():
    assert "deploy/certs/" in (ROOT / ".gitignore").read_text().split()
    script = DEPLOY / "make_certs.sh"
    assert script.stat().st_mode & 0o111, "make_certs.sh must be executable"
    subprocess.run(["bash", "-n", str(script)], check=True)


@pytest.mark.slow  # a ducf process per service and command (about 25 s): with the full suite
@pytest.mark.parametrize("compose", [COMPOSE, COMPOSE.parent / "docker-compose.secure.yml"], ids=["plain", "secure"])
def test_every_compose_command_is_a_valid_ducf_invocation(compose, tmp_path):
    """Each service's command parses and resolves its config (DUCF_DRY_RUN stops before connecting);
    each healthcheck's command exists."""
    import os
    import subprocess
    import sys

    env = dict(os.environ, DUCF_DRY_RUN="1", DUCF_CONFIG=str(COMPOSE.parent / "ducf.toml"), DUCF_CONNECT="tcp/127.0.0.1:1")
    commands = compose_commands(compose)
    assert commands
    for name, argv in commands.items():
        assert argv[0] == "ducf", name
        result = subprocess.run([sys.executable, "-m", "deploy.cli", *argv[1:]], env=env, capture_output=True, text=True, timeout=120)
        assert result.returncode == 0, (name, result.stderr[-2000:])
        assert "dry_run" in result.stderr, name
    for name, argv in compose_healthchecks(compose).items():
        result = subprocess.run([sys.executable, "-m", "deploy.cli", *argv[1:], "--help"], capture_output=True, text=True, timeout=60)
        assert result.returncode == 0 and "--max-age" in result.stdout, name


def dockerignored(path: str, patterns: list[str]) -> bool:
    """Whether .dockerignore's patterns leave ``path`` out of the build context (the last match wins)."""
    import fnmatch

    parts = path.split("/")
    prefixes = ["/".join(parts[: i + 1]) for i in range(len(parts))]
    excluded = False
    for p in patterns:
        negate, pat = p.startswith("!"), p.lstrip("!").rstrip("/")
        if pat.startswith("**/"):
            hit = any(fnmatch.fnmatch(part, pat[3:]) for part in parts)
        else:
            hit = any(fnmatch.fnmatch(prefix, pat) for prefix in prefixes)
        if hit:
            excluded = not negate
    return excluded


def test_dockerignore_sends_only_what_the_images_copy():
    patterns = [line.strip() for line in (ROOT / ".dockerignore").read_text().splitlines() if line.strip() and not line.startswith("#")]
    for secret_or_bulk in ("deploy/certs/ca.key", "deploy/certs/trainer-A.key", ".venv/bin/python", "venv/lib/x.so", "runs/up/A.sqlite",
                           ".git/config", "tests/unit/test_codec.py", "docs/figures/fl_perf.png", "common/__pycache__/codec.cpython-311.pyc"):
        assert dockerignored(secret_or_bulk, patterns), f"{secret_or_bulk} would be sent to the Docker daemon"
    for needed in ("pyproject.toml", "README.md", "common/codec.py", "vehicle_interactor/world.py", "edge_trainer/store.py",
                   "cloud_aggregator/daemon.py", "experiments/cli.py", "deploy/cli.py"):
        assert not dockerignored(needed, patterns), f"{needed} is copied by deploy/Dockerfile but left out of the context"
    copied = re.findall(r"^COPY (\S+)", (DEPLOY / "Dockerfile").read_text(), flags=re.M)
    for source in copied:
        probe = source.replace("*", "x") if "*" in source else (source.rstrip("/") + "/__init__.py" if source.endswith("/") else source)
        assert not dockerignored(probe, patterns), f"COPY {source}: left out of the context by .dockerignore"


def test_every_service_verifies_signatures_and_holds_only_its_own_key():
    for path in (COMPOSE, SECURE_COMPOSE):
        commands = compose_commands(path)
        for name in DUCF_SERVICES:
            flags = sets(commands[name])
            assert flags["security.trusted_keys"] == "/keys/public.json", (path.name, name)
            signer = None if name.startswith("vehicle-") else name
            assert flags.get("security.signing_key") == (None if signer is None else f"/keys/{signer}.key"), (path.name, name)
    services = load_compose()["services"]
    for name in DUCF_SERVICES:
        key_mounts = {t: src for t, src in mounts(services[name]).items() if t.startswith("/keys/")}
        signer = None if name.startswith("vehicle-") else name
        expected = {"/keys/public.json": "${DUCF_KEYS:-./keys}/public.json"}
        if signer:
            expected[f"/keys/{signer}.key"] = f"${{DUCF_KEYS:-./keys}}/{signer}.key"
        assert key_mounts == expected, name
    assert "deploy/keys/" in (ROOT / ".gitignore").read_text().split()


# ------------------------------------------------------------------ sites on their own networks, the WAN

WAN_COMPOSE = DEPLOY / "docker-compose.wan.yml"


def networks_of(compose: dict) -> dict[str, set[str]]:
    return {name: set(service.get("networks") or ()) for name, service in compose["services"].items()}


def test_each_site_has_its_own_network_and_only_its_router_has_an_uplink():
    compose = load_compose()
    nets = networks_of(compose)
    for x in DENSITIES:
        assert nets[f"trainer-{x}"] == nets[f"vehicle-{x}"] == {f"site-{x}"}, x  # nothing of the cloud is reachable
        assert nets[f"zenohd-{x}"] == {f"site-{x}", f"uplink-{x}"}, x
    assert nets["aggregator"] == {"cloud"}
    assert nets[CLOUD_ROUTER] == {"cloud", *(f"uplink-{x}" for x in DENSITIES)}
    on_site = {n for x in DENSITIES for n in nets[f"trainer-{x}"]}
    assert not on_site & (nets["aggregator"] | nets[CLOUD_ROUTER]), "a cloud service is on a site network"
    declared = compose["networks"]
    assert set(declared) == {"cloud", *(f"{kind}-{x}" for x in DENSITIES for kind in ("site", "uplink"))}
    assert all(declared[n] == {"internal": True} for n in declared if n != "cloud"), "site and uplink networks have no way out"


def test_only_the_cloud_router_publishes_a_port_and_on_loopback():
    for path in (COMPOSE, WAN_COMPOSE, SECURE_COMPOSE):
        for name, service in load_compose(path)["services"].items():
            for port in service.get("ports") or ():
                assert name in (CLOUD_ROUTER, *MONITORING) and str(port).startswith("127.0.0.1:"), (path.name, name, port)


def test_wan_override_puts_toxiproxy_on_every_uplink_and_the_cloud_router_behind_it():
    wan = load_compose(WAN_COMPOSE)["services"]
    proxies = {p["name"]: p for p in json.loads((DEPLOY / "toxiproxy.json").read_text())}
    assert set(wan["wan"]["networks"]) == {"cloud", *(f"uplink-{x}" for x in DENSITIES)}
    assert wan["wan"]["image"] == "ghcr.io/shopify/toxiproxy:2.11.0"
    assert wan[CLOUD_ROUTER]["networks"] == ["cloud"], "the cloud router must leave the uplinks: the proxy is the only way"
    for x in DENSITIES:
        proxy = proxies[f"uplink-{x}"]
        assert proxy["upstream"] == "zenohd:7447" and proxy["enabled"], x
        port = proxy["listen"].rsplit(":", 1)[1]
        command = wan[f"zenohd-{x}"]["command"]
        assert option(command, "--connect") == f"tcp/wan:{port}", x
        assert "wan" in wan[f"zenohd-{x}"]["depends_on"]
    assert len({p["listen"] for p in proxies.values()}) == len(proxies)


# ------------------------------------------------------------------------------ the monitoring profile

def test_prometheus_runs_only_in_the_monitoring_profile_on_every_network_it_scrapes():
    compose = load_compose()
    prometheus = compose["services"]["prometheus"]
    assert prometheus["profiles"] == ["monitoring"]
    assert mounts(prometheus)["/etc/prometheus/prometheus.yml"] == "./prometheus.yml"
    nets = networks_of(compose)
    for name in DUCF_SERVICES:  # each daemon's networks are all reachable from Prometheus
        assert nets[name] <= nets["prometheus"], name
    assert not any(s.get("profiles") for n, s in compose["services"].items() if n not in MONITORING)


def test_every_daemon_serves_metrics_and_the_scrape_config_names_each_one():
    compose = load_compose()
    config = yaml.safe_load(PROMETHEUS_CONFIG.read_text())
    targets = {t for job in config["scrape_configs"] for group in job["static_configs"] for t in group["targets"]}
    expected = set()
    for name in DUCF_SERVICES:
        env = compose["services"][name]["environment"]
        assert env["DUCF_METRICS_HOST"] == "0.0.0.0", name  # inside the container network, not its loopback
        expected.add(f"{name}:{env['DUCF_METRICS_PORT']}")
    assert targets == expected
    assert all(job["job_name"] for job in config["scrape_configs"]) and config["global"]["scrape_interval"]
