"""`ducf aggregator`: the cloud aggregator daemon."""

from __future__ import annotations

from common.runtime import (
    ConfigOpt, ConnectOpt, ConnectTimeoutOpt, LogJsonOpt, LogLevelOpt, MetricsHostOpt, MetricsPortOpt, SetOpt, StatsOpt, serve,
)


def aggregator(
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
    """Run federated rounds over the live edge trainers and publish the global model."""
    from cloud_aggregator.daemon import CloudAggregator

    serve("aggregator", CloudAggregator, config, set_, connect, stats, connect_timeout, log_json, log_level,
          metrics_at=None if metrics_port is None else (metrics_host, metrics_port))
