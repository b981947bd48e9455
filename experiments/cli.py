"""`ducf experiment PART`: the paper's experiments (Section V) on the running tiers (see experiments.suite)."""

from __future__ import annotations

import logging
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.runtime import ConfigOpt, LogJsonOpt, LogLevelOpt, SetOpt, daemon_config, fail, setup_logging

PART_NAMES = ("il", "rl", "fl", "selection", "rule", "all")
QUIET = ("ducf.up", "ducf.experiments.rl", "ducf.experiments.rule_sweep")  # one line per run, not per tier or episode


def experiment(
    part: Annotated[str, typer.Argument(help="il, rl, fl, selection, rule or all")],
    quick: Annotated[bool, typer.Option(help="the whole pipeline in a few minutes: 2 rounds of 60 steps, 2 seeds, 2 densities")] = False,
    out: Annotated[Path, typer.Option(help="output folder: results.json, report.md, the PNG figures, runs/")] = Path("runs/experiment"),
    seeds: Annotated[Optional[int], typer.Option(min=1, help="training runs per variant (default: 3, --quick 2)")] = None,
    figures_to: Annotated[Optional[Path], typer.Option(help="also copy the PNG figures into this folder (e.g. docs/figures)")] = None,
    report_only: Annotated[bool, typer.Option(help="only rebuild report.md and the figures from --out's results.json")] = False,
    config: ConfigOpt = None,
    set_: SetOpt = None,
    log_json: LogJsonOpt = False,
    log_level: LogLevelOpt = "INFO",
) -> None:
    """Run the paper's experiments over real processes; write results.json, figures and report.md into --out."""
    from experiments.profile import FULL, QUICK
    from experiments.suite import PARTS, rerender, run_parts

    setup_logging(log_json, log_level)
    if log_level.upper() == "INFO":
        for name in QUIET:
            logging.getLogger(name).setLevel(logging.WARNING)
    if part not in PART_NAMES:
        fail(f"PART must be one of {', '.join(PART_NAMES)}, got {part!r}")
    if report_only:
        try:
            rerender(out, figures_to)
        except FileNotFoundError as exc:
            fail(str(exc))
        typer.echo(f"rebuilt {out / 'report.md'} and the figures from {out / 'results.json'}")
        return
    daemon_config(config, list(set_ or []), None)  # a bad --set fails here, before any run starts
    profile = (QUICK if quick else FULL).with_seeds(seeds)
    parts = list(PARTS) if part == "all" else [part]
    results = run_parts(parts, out, profile, config, list(set_ or []), figures_to, progress=True)
    for name in parts:
        r = results["parts"][name]
        typer.echo(f"{name}: {r['wall_s']} s, figures {', '.join(r['figures'])}")
    typer.echo(f"wrote {out / 'results.json'} and {out / 'report.md'} ({results['meta']['last_invocation']['wall_s']} s)")
    failed = sorted(n for n in results["runs"] if results["runs"][n].get("failed"))
    if failed:
        typer.echo(f"failed runs (left out of every figure): {', '.join(failed)}", err=True)
        raise typer.Exit(1)
