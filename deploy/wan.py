"""The WAN between the sites and the cloud, made to misbehave: Toxiproxy's HTTP API, per uplink.

deploy/docker-compose.wan.yml puts Toxiproxy (service ``wan``) between each site router and the cloud
router: proxy ``uplink-X`` carries site X's router-to-router link. Toxiproxy's streams are named from
the connecting side: ``upstream`` is site → cloud, ``downstream`` cloud → site. A latency toxic acts on
one stream, so a round-trip latency L is L/2 on each; a bandwidth cap is set on both (a symmetric
link). Disabling a proxy closes its live connections at once and refuses new ones: a partition.

    python -m deploy.wan --project ducf show
    python -m deploy.wan --project ducf latency D 200 --jitter 20   # round trip, ms
    python -m deploy.wan --project ducf bandwidth D 125             # KB/s each way (1 Mbit/s)
    python -m deploy.wan --project ducf cut D ; python -m deploy.wan --project ducf heal D
    python -m deploy.wan --project ducf clear                       # every uplink back to plain

The API port (8474) is not published: the client reaches the ``wan`` container at its address on the
project's cloud network (a Linux host routes to its bridge networks), or give ``--url``.
"""

from __future__ import annotations

import json
import subprocess
import urllib.error
import urllib.request
from dataclasses import dataclass

import typer

API_PORT = 8474
STREAMS = ("upstream", "downstream")


class ToxiproxyError(RuntimeError):
    """Toxiproxy answered with an error, or not at all."""


def uplink(site: str) -> str:
    """The proxy that carries site ``site``'s uplink (deploy/toxiproxy.json)."""
    return f"uplink-{site}"


@dataclass
class Toxiproxy:
    """A small client of Toxiproxy's HTTP API (proxies, toxics), in plain HTTP calls."""

    url: str
    timeout_s: float = 10.0

    def _call(self, method: str, path: str, body: dict | None = None) -> object:
        data = None if body is None else json.dumps(body).encode()
        req = urllib.request.Request(self.url.rstrip("/") + path, data=data, method=method,
                                     headers={"Content-Type": "application/json"})
        try:
            with urllib.request.urlopen(req, timeout=self.timeout_s) as resp:
                text = resp.read()
        except urllib.error.HTTPError as exc:
            raise ToxiproxyError(f"{method} {path}: HTTP {exc.code} {exc.read()[:300]!r}") from exc
        except OSError as exc:
            raise ToxiproxyError(f"{method} {path}: {exc}") from exc
        return json.loads(text) if text.strip() else None

    def proxies(self) -> dict[str, dict]:
        return self._call("GET", "/proxies")

    def set_enabled(self, proxy: str, enabled: bool) -> None:
        self._call("POST", f"/proxies/{proxy}", {"enabled": enabled})

    def add_toxic(self, proxy: str, kind: str, stream: str, **attributes: int) -> None:
        if stream not in STREAMS:
            raise ValueError(f"stream must be one of {STREAMS}, got {stream!r}")
        self._call("POST", f"/proxies/{proxy}/toxics",
                   {"name": f"{kind}_{stream}", "type": kind, "stream": stream, "toxicity": 1.0, "attributes": attributes})

    def clear(self, proxy: str) -> None:
        """Every toxic removed and the proxy enabled: the plain link."""
        for toxic in self._call("GET", f"/proxies/{proxy}/toxics") or []:
            self._call("DELETE", f"/proxies/{proxy}/toxics/{toxic['name']}")
        self.set_enabled(proxy, True)

    def clear_all(self) -> None:
        for name in self.proxies():
            self.clear(name)

    # ---- the scenarios' faults, per uplink
    def latency(self, proxy: str, round_trip_ms: int, jitter_ms: int = 0) -> None:
        for stream in STREAMS:
            self.add_toxic(proxy, "latency", stream, latency=round_trip_ms // 2, jitter=jitter_ms // 2)

    def bandwidth(self, proxy: str, kbytes_per_s: int) -> None:
        for stream in STREAMS:
            self.add_toxic(proxy, "bandwidth", stream, rate=kbytes_per_s)


def toxiproxy_of(project: str, network: str = "cloud", service: str = "wan") -> Toxiproxy:
    """The API of project ``project``'s Toxiproxy, at its address on the project's ``network``."""
    ids = subprocess.run(["docker", "ps", "-q", "--filter", f"label=com.docker.compose.project={project}",
                          "--filter", f"label=com.docker.compose.service={service}"],
                         capture_output=True, text=True, timeout=30, check=True).stdout.split()
    if not ids:
        raise ToxiproxyError(f"no running `{service}` container in compose project {project!r} "
                             "(start it with -f deploy/docker-compose.wan.yml)")
    fmt = "{{json .NetworkSettings.Networks}}"
    nets = json.loads(subprocess.run(["docker", "inspect", "-f", fmt, ids[0]], capture_output=True, text=True, timeout=30,
                                     check=True).stdout)
    address = nets.get(f"{project}_{network}", {}).get("IPAddress")
    if not address:
        raise ToxiproxyError(f"the `{service}` container is not on network {project}_{network}")
    return Toxiproxy(f"http://{address}:{API_PORT}")


cli = typer.Typer(add_completion=False, no_args_is_help=True, help="Make the WAN of a compose deployment misbehave.")
_state: dict[str, Toxiproxy] = {}


@cli.callback()
def _connect(project: str = typer.Option("ducf", help="compose project name"),
             url: str = typer.Option(None, help="Toxiproxy's API (default: the project's `wan` container)")) -> None:
    try:
        _state["api"] = Toxiproxy(url) if url else toxiproxy_of(project)
    except (ToxiproxyError, subprocess.SubprocessError, OSError) as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(2) from exc


def _do(action) -> None:
    try:
        action(_state["api"])
    except ToxiproxyError as exc:
        typer.echo(f"error: {exc}", err=True)
        raise typer.Exit(1) from exc


@cli.command()
def show() -> None:
    """Every uplink: enabled or cut, and its toxics."""
    def action(api: Toxiproxy) -> None:
        for name, p in sorted(api.proxies().items()):
            toxics = ", ".join(f"{t['type']}/{t['stream']} {t['attributes']}" for t in p.get("toxics", [])) or "-"
            typer.echo(f"{name}: {'up' if p['enabled'] else 'CUT'} {p['listen']} -> {p['upstream']} toxics: {toxics}")
    _do(action)


@cli.command()
def latency(site: str, round_trip_ms: int, jitter: int = typer.Option(0, help="round-trip jitter, ms")) -> None:
    """Add round-trip latency (half on each direction) to a site's uplink."""
    _do(lambda api: api.latency(uplink(site), round_trip_ms, jitter))


@cli.command()
def bandwidth(site: str, kbytes_per_s: int) -> None:
    """Cap a site's uplink at KB/s in each direction (125 = 1 Mbit/s)."""
    _do(lambda api: api.bandwidth(uplink(site), kbytes_per_s))


@cli.command()
def cut(site: str) -> None:
    """Partition a site from the cloud: its uplink's connections close, new ones are refused."""
    _do(lambda api: api.set_enabled(uplink(site), False))


@cli.command()
def heal(site: str) -> None:
    """Let a cut site's uplink carry traffic again."""
    _do(lambda api: api.set_enabled(uplink(site), True))


@cli.command()
def clear() -> None:
    """Every uplink back to a plain, enabled link."""
    _do(lambda api: api.clear_all())


if __name__ == "__main__":
    cli()
