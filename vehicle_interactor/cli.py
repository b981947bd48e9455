"""`ducf vehicle`: the vehicle interactor daemon of one intersection."""

from __future__ import annotations

from typing import Annotated

import typer

from common.runtime import (
    ConfigOpt, ConnectOpt, ConnectTimeoutOpt, StatsOpt, LogJsonOpt, LogLevelOpt, SetOpt, check_intersection, daemon_config, run_daemon, setup_logging,
)


def vehicle(
    intersection: Annotated[str, typer.Option(help="intersection id, e.g. A")],
    density: Annotated[float, typer.Option(help="veh/lane/hour")],
    config: ConfigOpt = None,
    set_: SetOpt = None,
    connect: ConnectOpt = None,
    stats: StatsOpt = None,
    connect_timeout: ConnectTimeoutOpt = None,
    log_json: LogJsonOpt = False,
    log_level: LogLevelOpt = "INFO",
) -> None:
    """Simulate one intersection; every vehicle uploads its experience to the edge trainer."""
    from vehicle_interactor.daemon import VehicleInteractor

    setup_logging(log_json, log_level)
    cfg = daemon_config(config, set_, connect)
    check_intersection(intersection, density, allow_zero=True)
    run_daemon("vehicle", cfg, lambda s, stop: VehicleInteractor(cfg, s, intersection, density, stop), stats, connect_timeout)
