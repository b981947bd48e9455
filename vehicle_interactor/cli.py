"""`ducf vehicle`: the vehicle interactor daemon of one intersection."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated, Optional

import typer

from common.runtime import ConfigOpt, ConnectOpt, LogJsonOpt, LogLevelOpt, SetOpt, daemon_config, fail, run_daemon, setup_logging


def vehicle(
    intersection: Annotated[str, typer.Option(help="intersection id, e.g. A")],
    density: Annotated[float, typer.Option(help="veh/lane/hour")],
    config: ConfigOpt = None,
    set_: SetOpt = None,
    connect: ConnectOpt = None,
    stats: Annotated[Optional[Path], typer.Option(help="write counters and per-episode metrics here (JSON) at exit")] = None,
    connect_timeout: Annotated[Optional[float], typer.Option(help="seconds to wait for the router (default: for ever)")] = None,
    log_json: LogJsonOpt = False,
    log_level: LogLevelOpt = "INFO",
) -> None:
    """Simulate one intersection; every vehicle uploads its experience to the edge trainer."""
    from common.keys import check_id
    from vehicle_interactor.daemon import VehicleInteractor

    setup_logging(log_json, log_level)
    cfg = daemon_config(config, set_, connect)
    try:
        check_id(intersection, "intersection id")
    except ValueError as exc:
        fail(str(exc))
    if not density >= 0:
        fail(f"--density must be ≥ 0 veh/lane/hour, got {density}")
    run_daemon("vehicle", cfg, lambda s, stop: VehicleInteractor(cfg, s, intersection, density, stop), stats, connect_timeout)
