"""A compose deployment driven from the host, as its user would: the tests and benchmarks of deploy/.

`Deployment` runs ``docker compose`` with given files under a project name, reads each daemon's own
health file (common/health.py) and its experience store, finds a daemon's host pid (to SIGKILL it as a
crash would), and reads each container's byte counters per network from its network namespace
(/proc/PID/net/dev, the interface matched to its network by MAC address): traffic measured on the
interfaces themselves. It needs a local Docker engine with the compose plugin, and root for the
counters (the host's /proc of another user's process).
"""

from __future__ import annotations

import json
import os
import shutil
import subprocess
import time
import uuid
from pathlib import Path

ROOT = Path(__file__).resolve().parents[1]
HEALTH_FILE = "/tmp/ducf-health.json"


def docker_available() -> str | None:
    """None when a Docker engine with the compose plugin answers; else why not."""
    if shutil.which("docker") is None:
        return "no docker command"
    for argv in (["docker", "info"], ["docker", "compose", "version"]):
        try:
            r = subprocess.run(argv, capture_output=True, text=True, timeout=30)
        except subprocess.TimeoutExpired:
            return f"`{' '.join(argv)}` hung"
        if r.returncode != 0:
            return f"`{' '.join(argv)}` failed: {(r.stderr or r.stdout).strip()[-300:]}"
    return None


def wait_for(predicate, timeout_s: float, what: str, poll_s: float = 2.0):
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        value = predicate()
        if value:
            return value
        time.sleep(poll_s)
    raise AssertionError(f"timed out after {timeout_s:.0f} s waiting for {what}")


def compose_env(tmp: Path, toml: str, project_prefix: str, **extra: str) -> dict[str, str]:
    """The environment of a deployment of one's own: a TOML (DUCF_TOML), a key set made as deploy/README
    says (`ducf keys init`, DUCF_KEYS, kept if ``tmp`` has one) and a fresh project name."""
    (tmp / "ducf.toml").write_text(toml)
    if not (tmp / "keys").exists():
        subprocess.run(["ducf", "keys", "init", str(tmp / "keys")], check=True, capture_output=True, timeout=60)
    return dict(os.environ, COMPOSE_PROJECT_NAME=f"{project_prefix}{uuid.uuid4().hex[:6]}", DUCF_TOML=str(tmp / "ducf.toml"),
                DUCF_KEYS=str(tmp / "keys"), **extra)


def connection_probe(targets: list[tuple[str, int]]) -> str:
    """Python code, to run inside a container, that prints each (host, port) it can open a TCP connection
    to (3 s each, all at once)."""
    return ("import socket\n"
            "from concurrent.futures import ThreadPoolExecutor\n"
            "def reach(target):\n"
            "    try:\n"
            "        socket.create_connection(target, timeout=3).close(); return target\n"
            "    except OSError:\n"
            "        return None\n"
            f"for t in ThreadPoolExecutor(32).map(reach, {targets!r}):\n"
            "    if t: print(*t)\n")


def reached(stdout: str) -> list[tuple[str, int]]:
    """What :func:`connection_probe` printed."""
    return [(h, int(p)) for h, p in (line.split() for line in stdout.splitlines() if line.strip())]


def interface_bytes(pid: int | str) -> dict[str, tuple[int, int]]:
    """(rx, tx) bytes of each interface of process ``pid``'s network namespace."""
    out = {}
    for line in Path(f"/proc/{pid}/net/dev").read_text().splitlines()[2:]:
        name, _, rest = line.partition(":")
        fields = rest.split()
        out[name.strip()] = (int(fields[0]), int(fields[8]))
    return out


class Deployment:
    """`docker compose` with the given file arguments, under the project name in ``env``."""

    def __init__(self, files: list[str], env: dict[str, str]):
        self.files, self.env = files, env

    @property
    def project(self) -> str:
        return self.env["COMPOSE_PROJECT_NAME"]

    def compose(self, *args: str, timeout: float = 300, check: bool = True) -> subprocess.CompletedProcess:
        r = subprocess.run(["docker", "compose", *self.files, *args], cwd=ROOT, env=self.env, capture_output=True, text=True,
                           timeout=timeout)
        if check and r.returncode != 0:
            raise AssertionError(f"docker compose {' '.join(args)} exited {r.returncode}:\n{r.stdout[-3000:]}\n{r.stderr[-5000:]}")
        return r

    def logs(self) -> str:
        return self.compose("logs", "--no-color", "--tail", "150", timeout=120, check=False).stdout

    def container(self, service: str) -> str:
        return self.compose("ps", "-q", service).stdout.strip()

    def inspect(self, service: str, fmt: str) -> str:
        return subprocess.run(["docker", "inspect", "-f", fmt, self.container(service)], capture_output=True, text=True,
                              timeout=30, check=True).stdout.strip()

    def health_file(self, service: str) -> dict | None:
        """The daemon's own counters (its health file), or None while it is not running."""
        r = self.compose("exec", "-T", service, "cat", HEALTH_FILE, check=False, timeout=60)
        try:
            return json.loads(r.stdout) if r.returncode == 0 else None
        except ValueError:
            return None

    def states(self) -> dict[str, dict]:
        out = self.compose("ps", "--all", "--format", "json").stdout
        rows = [json.loads(line) for line in out.splitlines() if line.strip()] if not out.lstrip().startswith("[") else json.loads(out)
        return {row["Service"]: row for row in rows}

    def total_added(self, x: str) -> int | None:
        """Experiences ever added to trainer-X's store (its SQLite sequence: deletions do not lower it)."""
        code = ("import sqlite3; db = sqlite3.connect('file:/data/experience/%s.sqlite?mode=ro', uri=True, timeout=30); "
                "row = db.execute(\"SELECT seq FROM sqlite_sequence WHERE name = 'experience'\").fetchone(); print(row[0] if row else 0)") % x
        r = self.compose("exec", "-T", f"trainer-{x}", "python", "-c", code, check=False, timeout=60)
        return int(r.stdout.strip()) if r.returncode == 0 and r.stdout.strip().isdigit() else None

    def daemon_host_pid(self, service: str) -> int:
        """The host pid of the `ducf` process in a service's container (the child of its init process)."""
        init_pid = self.inspect(service, "{{.State.Pid}}")
        children = subprocess.run(["pgrep", "-P", init_pid], capture_output=True, text=True, timeout=10).stdout.split()
        assert children, f"{service}: no process under its init (pid {init_pid})"
        return int(children[0])

    def networks(self, service: str) -> dict[str, dict]:
        """The service's networks by their compose name (without the project prefix): address, MAC."""
        nets = json.loads(self.inspect(service, "{{json .NetworkSettings.Networks}}"))
        prefix = f"{self.project}_"
        return {name.removeprefix(prefix): v for name, v in nets.items()}

    def bytes_by_network(self, service: str) -> dict[str, tuple[int, int]]:
        """(rx, tx) bytes of the service's container on each of its networks, read on its interfaces."""
        pid = self.inspect(service, "{{.State.Pid}}")
        counters = interface_bytes(pid)
        by_mac = {}
        for iface in counters:
            try:
                by_mac[Path(f"/proc/{pid}/root/sys/class/net/{iface}/address").read_text().strip()] = iface
            except OSError:
                continue
        return {net: counters[by_mac[v["MacAddress"]]] for net, v in self.networks(service).items() if v.get("MacAddress") in by_mac}

    def address(self, service: str, network: str) -> str:
        return self.networks(service)[network]["IPAddress"]
