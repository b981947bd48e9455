"""What every DUCF daemon shares: logging, stop signals, config from options and environment, exit codes.

Logs are one line per event: ``event key=value …`` for people, or one JSON object per line with
``--log-json`` for machines. Figures go in fields, never only in prose.
"""

from __future__ import annotations

import json
import logging
import os
import signal
import sys
import threading
import time
from pathlib import Path
from typing import Annotated, Any, Optional

import typer

from common.config import ConfigError, DUCFConfig, load_config, split_override

# Exit codes that mean something to an operator or a supervisor.
EXIT_OK = 0
EXIT_ERROR = 1  # an unexpected failure (a bug): the log has the traceback
EXIT_USAGE = 2  # bad option or config value: fix the command line or the TOML file
EXIT_NO_ROUTER = 3  # could not reach the Zenoh router in time
EXIT_QUORUM = 4  # the aggregator could not gather a quorum of trainers

#: the one table of what a daemon's exit code means (docs and `run_daemon` read it; tests check it is complete)
EXIT_CODES = {
    EXIT_OK: "done, or stopped by a signal",
    EXIT_ERROR: "an unexpected failure (a bug): the log has the traceback",
    EXIT_USAGE: "bad option or config value",
    EXIT_NO_ROUTER: "no Zenoh router answered in time",
    EXIT_QUORUM: "the aggregator could not gather a quorum of trainers",
}


class GaveUp(RuntimeError):
    """A daemon stopped on purpose: the subclass carries the exit code that tells its supervisor why, so
    `run_daemon` maps an exception to a code without knowing the tiers (common imports no tier)."""

    exit_code = EXIT_ERROR


def exit_code_of(exc: BaseException) -> int:
    """The exit code ``exc`` ends a daemon with: its own ``exit_code`` (a :class:`GaveUp`), 2 for bad input
    (a ValueError), else 1."""
    if isinstance(exc, GaveUp):
        return exc.exit_code
    return EXIT_USAGE if isinstance(exc, ValueError) else EXIT_ERROR

ConfigOpt = Annotated[Optional[Path], typer.Option("--config", envvar="DUCF_CONFIG", help="TOML config file")]
SetOpt = Annotated[Optional[list[str]], typer.Option("--set", help="override a config value, e.g. learning.lr=5e-4")]
ConnectOpt = Annotated[
    Optional[list[str]], typer.Option("--connect", envvar="DUCF_CONNECT", help="router endpoint(s), e.g. tcp/127.0.0.1:7447")
]
LogJsonOpt = Annotated[bool, typer.Option("--log-json", help="one JSON object per log line")]
StatsOpt = Annotated[Optional[Path], typer.Option(help="write the daemon's counters here (JSON) at exit")]
ConnectTimeoutOpt = Annotated[Optional[float], typer.Option(help="seconds to wait for the router (default: for ever)")]
LogLevelOpt = Annotated[str, typer.Option("--log-level", help="DEBUG, INFO, WARNING …")]
MetricsPortOpt = Annotated[Optional[int], typer.Option(
    "--metrics-port", envvar="DUCF_METRICS_PORT", min=1, max=65535, help="serve Prometheus metrics on http://HOST:PORT/metrics (default: off)")]
MetricsHostOpt = Annotated[str, typer.Option(
    "--metrics-host", envvar="DUCF_METRICS_HOST", help="the address /metrics listens on (0.0.0.0 in a container)")]


class _JsonFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        out = {"ts": round(record.created, 3), "level": record.levelname, "logger": record.name, "event": record.getMessage()}
        out.update(getattr(record, "fields", {}))
        if record.exc_info:
            out["exc"] = self.formatException(record.exc_info)
        return json.dumps(out, default=str)


class _TextFormatter(logging.Formatter):
    def format(self, record: logging.LogRecord) -> str:
        fields = getattr(record, "fields", {})
        text = super().format(record)
        if fields:
            text += " " + " ".join(f"{k}={_fmt(v)}" for k, v in fields.items())
        return text


def _fmt(value: Any) -> str:
    if isinstance(value, float):
        return f"{value:.6g}"
    return json.dumps(value) if isinstance(value, (str, list, dict)) and (not isinstance(value, str) or " " in value) else str(value)


def setup_logging(log_json: bool = False, level: str = "INFO") -> None:
    handler = logging.StreamHandler(sys.stderr)
    handler.setFormatter(_JsonFormatter() if log_json else _TextFormatter("%(asctime)s %(levelname)s %(name)s %(message)s"))
    root = logging.getLogger()
    root.handlers[:] = [handler]
    try:
        root.setLevel(level.upper())
    except ValueError:
        fail(f"--log-level must be DEBUG, INFO, WARNING or ERROR, got {level!r}")


def event(logger: logging.Logger, name: str, level: int = logging.INFO, /, **fields: Any) -> None:
    """Log one event with machine-parsable fields."""
    logger.log(level, name, extra={"fields": fields})


def fail(message: str, code: int = EXIT_USAGE) -> None:
    """A one-line error on stderr and a meaningful exit code; never a traceback for bad input."""
    typer.echo(f"error: {message}", err=True)
    raise typer.Exit(code)


def check_intersection(intersection: str, density: float, allow_zero: bool) -> None:
    """Exit 2 with a one-line error unless the id is a valid key segment and the density makes sense."""
    from common.keys import check_id

    try:
        check_id(intersection, "intersection id")
    except ValueError as exc:
        fail(str(exc))
    if not (density >= 0 if allow_zero else density > 0):
        fail(f"--density must be {'≥' if allow_zero else '>'} 0 veh/lane/hour, got {density}")


def daemon_config(config: Path | None, sets: list[str] | None, connect: list[str] | None) -> DUCFConfig:
    """Defaults ← TOML (--config or $DUCF_CONFIG) ← --set ← --connect/$DUCF_CONNECT; exits 2 when bad."""
    overrides: dict[str, Any] = {}
    try:
        for item in sets or []:
            key, value = split_override(item)
            overrides[key] = value
        endpoints = [e.strip() for c in (connect or []) for e in c.split(",") if e.strip()]
        if endpoints:
            overrides["zenoh.connect"] = endpoints
        return load_config(config, overrides)
    except ConfigError as exc:
        fail(str(exc))


def masked(cfg: DUCFConfig) -> dict[str, Any]:
    """The resolved config for the start-up line, with key material paths masked."""
    data = cfg.model_dump(mode="json")
    for key in ("tls_key",):
        if data["zenoh"].get(key):
            data["zenoh"][key] = "***"
    return data


# How long a daemon may take to stop once signalled before it ends itself (the launcher kills at 15 s).
STOP_GRACE_S = 10.0


class StopFlag:
    """Set by SIGINT/SIGTERM (or by code); daemons poll it between units of work.

    With `exit_grace_s`, a signal is also seen by a watcher thread through the wakeup fd, so it is noticed
    even while the main thread sits in native code (a blocking Zenoh put or close), and the process ends
    itself `exit_grace_s` later if it has not yet: a daemon persists what it must as it goes, so a forced
    exit loses at most its last counters, which it writes first when it can."""

    def __init__(self, install: bool = True, exit_grace_s: float | None = None) -> None:
        self.event = threading.Event()
        self.signal: str | None = None
        self.on_forced_exit: Any = None  # called (best effort) just before a forced exit
        self._grace = exit_grace_s
        self._armed = threading.Lock()
        if install and threading.current_thread() is threading.main_thread():
            for sig in (signal.SIGINT, signal.SIGTERM):
                signal.signal(sig, self._handle)
            if exit_grace_s is not None:
                read_fd, write_fd = os.pipe()
                os.set_blocking(write_fd, False)
                signal.set_wakeup_fd(write_fd, warn_on_full_buffer=False)
                threading.Thread(target=self._watch_signals, args=(read_fd,), name="stop-watch", daemon=True).start()

    def _handle(self, signum: int, _frame: Any) -> None:
        self.signal = signal.Signals(signum).name
        self.event.set()

    def _watch_signals(self, read_fd: int) -> None:
        while True:
            data = os.read(read_fd, 1)
            if not data:
                return
            if data[0] in (signal.SIGINT, signal.SIGTERM):
                self.signal = signal.Signals(data[0]).name
                self.event.set()
                self.exit_after_grace(EXIT_OK)

    def exit_after_grace(self, code: int) -> None:
        """Arm (once) the forced exit: in `exit_grace_s` the process ends with `code` whatever it is doing."""
        if self._grace is None or not self._armed.acquire(blocking=False):
            return
        threading.Thread(target=self._force_exit, args=(code,), name="stop-grace", daemon=True).start()

    def _force_exit(self, code: int) -> None:
        time.sleep(self._grace)
        try:
            if self.on_forced_exit is not None:
                self.on_forced_exit()
            event(logging.getLogger("ducf"), "exit_forced", logging.WARNING, grace_s=self._grace, exit_code=code)
        finally:
            exit_now(code)

    def set(self) -> None:
        self.event.set()

    def __bool__(self) -> bool:
        return self.event.is_set()

    def wait(self, seconds: float) -> bool:
        return self.event.wait(seconds)


def write_json(path: Path | None, data: dict) -> None:
    """Atomically write a JSON file (daemon stats at exit)."""
    if path is None:
        return
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    tmp = path.with_suffix(path.suffix + ".tmp")
    tmp.write_text(json.dumps(data, indent=1))
    os.replace(tmp, path)


def wait_until(predicate, timeout_s: float, stop: StopFlag | None = None, poll_s: float = 0.02) -> bool:
    deadline = time.monotonic() + timeout_s
    while not predicate():
        if (stop is not None and stop) or time.monotonic() >= deadline:
            return False
        time.sleep(poll_s)
    return True


def open_with_retry(cfg: DUCFConfig, stop: StopFlag, timeout_s: float | None, logger: logging.Logger):
    """Open the session, retrying in 1 s attempts so that SIGTERM still works while no router is up;
    exit 3 after `timeout_s` (None: wait for ever), exit 0 if stopped while waiting."""
    import zenoh

    from common.zenoh_session import make_config

    deadline = None if timeout_s is None else time.monotonic() + timeout_s
    attempt = min(1.0, timeout_s) if timeout_s else 1.0
    waiting = False
    while True:
        try:
            return zenoh.open(make_config(cfg.zenoh, connect_timeout_s=attempt))
        except Exception as exc:  # zenoh raises a plain ZError when no router answers in time
            if stop:
                event(logger, "stopped", signal=stop.signal, while_="waiting for the router")
                raise typer.Exit(EXIT_OK) from None
            if deadline is not None and time.monotonic() >= deadline:
                event(logger, "no_router", logging.ERROR, endpoints=list(cfg.zenoh.connect), reason=str(exc))
                raise typer.Exit(EXIT_NO_ROUTER) from None
            if not waiting:
                event(logger, "waiting_for_router", logging.WARNING, endpoints=list(cfg.zenoh.connect))
                waiting = True


def serve_stats(bus, daemon):
    """Answer gets on ``ducf/stats/{role}/{id}`` with the daemon's counters as JSON (``ducf status`` reads them).

    A selector ``?fields=a,b`` gets only those top-level keys: a viewer that polls every few seconds
    (`ducf dashboard`) then does not pull a vehicle's per-vehicle table (up to 10,000 rows) each time."""
    from common import keys

    first = daemon.stats()
    key = keys.stats(first["role"], first.get("intersection") or "cloud")

    def answer(params: dict[str, str]) -> bytes | None:
        try:
            stats = daemon.stats()
            fields = params.get("fields")
            if fields:
                wanted = set(fields.split(","))
                stats = {k: v for k, v in stats.items() if k in wanted}
            return json.dumps(stats, default=str).encode()
        except Exception as exc:  # the stats are best effort
            logging.getLogger("ducf").debug("stats query failed: %s", exc)
            return None

    return bus.serve(key, answer)


def run_daemon(name: str, cfg: DUCFConfig, build, stats: Path | None, connect_timeout_s: float | None = None,
               metrics_at: tuple[str, int] | None = None) -> None:
    """Open the Zenoh session, build the daemon on its bus port (common/bus.py), run it until done or signalled, write its stats; with
    ``metrics_at`` (host, port) it serves Prometheus metrics there while it runs (common/metrics.py).

    Exit codes: :data:`EXIT_CODES` (0 done or stopped by a signal, 2 bad config, 3 no router in time,
    4 no quorum, 1 a bug); an exception's code is :func:`exit_code_of`.
    """
    logger = logging.getLogger(f"ducf.{name}")
    event(logger, "starting", daemon=name, config=masked(cfg))
    if os.environ.get("DUCF_DRY_RUN"):  # the command line and config are valid: stop before connecting
        event(logger, "dry_run", daemon=name)
        return
    from common.bus import ZenohBus
    from common.health import clear_health_file, start_health_writer  # health writes with write_json below

    clear_health_file()
    stop = StopFlag(exit_grace_s=STOP_GRACE_S)
    session = open_with_retry(cfg, stop, connect_timeout_s, logger)
    code = EXIT_OK
    daemon = None
    stats_queryable = None
    health = None
    try:
        bus = ZenohBus(session)
        daemon = build(bus, stop)
        stop.on_forced_exit = lambda: write_json(stats, final_stats(daemon))
        stats_queryable = serve_stats(bus, daemon)
        health = start_health_writer(daemon.stats)
        if metrics_at is not None:
            from common import metrics

            try:
                metrics.start(metrics_at[1], metrics_at[0], daemon.stats)
            except OSError as exc:  # a taken port is a bad option, like any other
                raise ValueError(f"--metrics-port {metrics_at[1]} on {metrics_at[0]}: {exc.strerror or exc}") from None
        daemon.run()
    except typer.Exit:
        raise
    except ValueError as exc:
        event(logger, "bad_input", logging.ERROR, reason=str(exc))
        code = exit_code_of(exc)
    except RuntimeError as exc:
        event(logger, "gave_up", logging.ERROR, reason=str(exc))
        code = exit_code_of(exc)
    except Exception:
        logger.exception("crashed")
        code = EXIT_ERROR
    finally:
        stop.exit_after_grace(code)  # closing a session has been seen to hang: never for longer than the grace
        stop.on_forced_exit = None
        if health is not None:
            health.close()
        if metrics_at is not None:
            from common import metrics

            metrics.stop()
        if stats_queryable is not None:
            stats_queryable.undeclare()
        if daemon is not None:
            write_json(stats, final_stats(daemon))
        session.close()
        event(logger, "stopped", daemon=name, signal=stop.signal, exit_code=code)
    exit_now(code)


def final_stats(daemon) -> dict:
    """The daemon's counters for its stats file, with the process's peak resident memory."""
    import resource

    return {**daemon.stats(), "peak_rss_mb": round(resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024, 1)}


def exit_now(code: int) -> None:
    """End the process with ``code`` once a daemon has stopped: its stats are written, its store closed and
    its session closed, so nothing is left to save. Interpreter teardown is skipped on purpose: with torch's
    and Zenoh's native threads it now and then hung after the last log line (measured in `ducf up` runs),
    and a supervisor then had to kill a daemon that had finished cleanly."""
    logging.shutdown()
    sys.stdout.flush()
    sys.stderr.flush()
    os._exit(code)


def serve(name: str, build, config, set_, connect, stats, connect_timeout, log_json, log_level, check=None,
          metrics_at: tuple[str, int] | None = None) -> None:
    """A daemon command's whole body: logging, config, validation, then `run_daemon`.

    `build(cfg, bus, stop)` makes the daemon; `check()` validates command-line values (exit 2);
    `metrics_at` is (host, port) of its `/metrics`, or None (the default: no metrics served).
    """
    setup_logging(log_json, log_level)
    cfg = daemon_config(config, set_, connect)
    if check is not None:
        check()
    run_daemon(name, cfg, lambda s, stop: build(cfg, s, stop), stats, connect_timeout, metrics_at)


IntersectionOpt = Annotated[str, typer.Option(help="intersection id, e.g. A")]
DensityOpt = Annotated[float, typer.Option(help="veh/lane/hour (the trainer reports it as its Dₙ)")]
ModelOpt = Annotated[Optional[Path], typer.Option("--model", help="a model file (GlobalModel or EdgeModel message) to start from")]


def intersection_daemon(name: str, summary: str, build, allow_zero_density: bool, model_key: str):
    """The typer command of a per-intersection daemon (`ducf vehicle`, `ducf trainer`).

    `build(cfg, bus, stop, intersection, density)` makes the daemon; everything else — options,
    logging, config, validation, the session and exit codes — is the same for both. ``--model FILE``
    sets the config value `model_key` (the model file the daemon starts from).
    """

    def command(
        intersection: IntersectionOpt,
        density: DensityOpt,
        model: ModelOpt = None,
        config: ConfigOpt = None,
        set_: SetOpt = None,
        connect: ConnectOpt = None,
        stats: StatsOpt = None,
        connect_timeout: ConnectTimeoutOpt = None,
        log_json: LogJsonOpt = False,
        log_level: LogLevelOpt = "INFO",
        metrics_port: MetricsPortOpt = None,
        metrics_host: MetricsHostOpt = "127.0.0.1",
    ) -> None:
        if model is not None:
            set_ = [*(set_ or []), f"{model_key}={json.dumps(str(model))}"]
        serve(name, lambda cfg, s, stop: build(cfg, s, stop, intersection, density), config, set_, connect, stats,
              connect_timeout, log_json, log_level,
              check=lambda: check_intersection(intersection, density, allow_zero=allow_zero_density),
              metrics_at=None if metrics_port is None else (metrics_host, metrics_port))

    command.__name__ = name
    command.__doc__ = summary
    return command
