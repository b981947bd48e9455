"""`ducf dashboard --connect ENDPOINT [--port 8050]`: serve the live page of the deployment behind a router."""

from __future__ import annotations

import logging
import socket
import threading
from typing import Annotated, Optional

import typer

from common.runtime import ConfigOpt, ConnectOpt, ConnectTimeoutOpt, LogJsonOpt, LogLevelOpt, SetOpt, StopFlag, daemon_config, event, fail, \
    open_with_retry, setup_logging

log = logging.getLogger("ducf.dashboard")
STATS_EVERY_S = 3.0  # refusals change slowly; each poll is one get with one small reply per daemon


def dashboard(
    connect: ConnectOpt = None,
    port: Annotated[int, typer.Option(min=1, max=65535, help="the page's TCP port")] = 8050,
    host: Annotated[str, typer.Option(help="the address the page listens on (anything but loopback exposes the run)")] = "127.0.0.1",
    watch_experience: Annotated[bool, typer.Option(
        help="also count experience messages (only on a single router: on a site router it pulls experience to this client)")] = False,
    push_hz: Annotated[float, typer.Option(min=0.5, max=30, help="state pushes a second to each open page")] = 4.0,
    connect_timeout: ConnectTimeoutOpt = None,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    log_json: LogJsonOpt = False,
    log_level: LogLevelOpt = "INFO",
) -> None:
    """Serve a live web page of a DUCF deployment: intersections, rounds and losses, traffic, live nodes."""
    import uvicorn

    from common.bus import ZenohBus
    from deploy.dashboard.feed import Feed
    from deploy.dashboard.server import make_app

    setup_logging(log_json, log_level)
    cfg = daemon_config(config, set_, connect)
    feed = Feed(cfg, watch_experience=watch_experience)
    stop = StopFlag(install=False)  # uvicorn handles SIGINT/SIGTERM; this flag only ends the stats poller
    session = open_with_retry(cfg, stop, connect_timeout, log)
    feed.attach(ZenohBus(session))

    def poll() -> None:
        while not stop.wait(STATS_EVERY_S):
            try:
                feed.poll_stats()
            except Exception as exc:  # a router going away must not end the page; the next poll tries again
                log.debug("stats poll failed: %s", exc)

    try:
        sock = socket.create_server((host, port))  # bound here, so a taken port is a clear exit 2
    except OSError as exc:
        feed.detach()
        session.close()
        fail(f"--port {port} on {host}: {exc.strerror or exc}")
    poller = threading.Thread(target=poll, name="stats-poll", daemon=True)
    poller.start()
    server = uvicorn.Server(uvicorn.Config(make_app(feed, push_hz), log_level="warning", lifespan="off"))
    event(log, "dashboard_started", url=f"http://{host}:{port}/", connect=list(cfg.zenoh.connect), watch_experience=watch_experience)
    try:
        server.run(sockets=[sock])
    finally:
        stop.set()
        feed.detach()
        session.close()
        event(log, "dashboard_stopped")
