"""`ducf trainer`: the edge trainer daemon of one intersection."""

from __future__ import annotations

from typing import Annotated

import typer

from common.runtime import (
    ConfigOpt, ConnectOpt, ConnectTimeoutOpt, StatsOpt, LogJsonOpt, LogLevelOpt, SetOpt, check_intersection, daemon_config, run_daemon, setup_logging,
)


def trainer(
    intersection: Annotated[str, typer.Option(help="intersection id, e.g. A")],
    density: Annotated[float, typer.Option(help="veh/lane/hour: the density this trainer reports (Dₙ)")],
    config: ConfigOpt = None,
    set_: SetOpt = None,
    connect: ConnectOpt = None,
    stats: StatsOpt = None,
    connect_timeout: ConnectTimeoutOpt = None,
    log_json: LogJsonOpt = False,
    log_level: LogLevelOpt = "INFO",
) -> None:
    """Store an intersection's experience, imitate the rule, and take part in federated rounds."""
    import torch

    from edge_trainer.daemon import EdgeTrainer

    setup_logging(log_json, log_level)
    cfg = daemon_config(config, set_, connect)
    check_intersection(intersection, density, allow_zero=False)
    torch.set_num_threads(1)
    run_daemon("trainer", cfg, lambda s, stop: EdgeTrainer(cfg, s, intersection, density, stop), stats, connect_timeout)
