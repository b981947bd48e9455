"""`ducf health`: a container health check that reads the daemon's own health file (common/health.py)."""

from __future__ import annotations

import json
import os
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.health import DEFAULT_MAX_AGE_S, HEALTH_FILE_ENV, file_age_s, readiness_problem


def health(
    file: Annotated[Optional[Path], typer.Option(help=f"the daemon's health file (default: ${HEALTH_FILE_ENV})")] = None,
    max_age: Annotated[float, typer.Option(help="seconds after which the file counts as stale")] = DEFAULT_MAX_AGE_S,
) -> None:
    """Exit 0 when the daemon writing the health file is fresh and ready for its role, 1 (saying why) otherwise."""
    path = file or (Path(os.environ[HEALTH_FILE_ENV]) if os.environ.get(HEALTH_FILE_ENV) else None)
    if path is None:
        typer.echo(f"ducf health: no --file and no ${HEALTH_FILE_ENV}", err=True)
        raise typer.Exit(2)
    try:
        age = file_age_s(path)
        stats = json.loads(path.read_text())
    except (OSError, ValueError) as exc:
        typer.echo(f"unhealthy: cannot read {path}: {exc}", err=True)
        raise typer.Exit(1) from None
    problem = readiness_problem(stats, age, max_age)
    if problem is not None:
        typer.echo(f"unhealthy: {stats.get('role', '?') if isinstance(stats, dict) else '?'}: {problem}", err=True)
        raise typer.Exit(1)
    typer.echo(f"healthy: {stats['role']} {stats.get('intersection') or 'cloud'}")
