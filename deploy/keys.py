"""`ducf keys init DIR`: the key set that signs round starts, models and updates (common/signing.py)."""

from __future__ import annotations

from pathlib import Path
from typing import Annotated

import typer

from common.runtime import fail


def keys(
    action: Annotated[str, typer.Argument(help="init: make the key set (identities that have a key keep it)")],
    directory: Annotated[Path, typer.Argument(help="where the key files go (e.g. deploy/keys)")],
    intersections: Annotated[str, typer.Option(help="intersection ids, comma-separated: one trainer key each")] = "A,B,C,D",
) -> None:
    """Make the signing keys of the aggregator and of each trainer, and public.json, which every receiver trusts."""
    from common.signing import PUBLIC_FILE, init_key_set

    if action != "init":
        fail(f"unknown action {action!r}: the one action is init")
    xs = [x.strip() for x in intersections.split(",") if x.strip()]
    try:
        files = init_key_set(directory, xs)
    except ValueError as exc:
        fail(str(exc))
    for identity, path in files.items():
        typer.echo(f"{identity}: {path}")
    typer.echo(f"trusted keys: {directory / PUBLIC_FILE}")
