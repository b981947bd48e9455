"""`ducf sim`: run one intersection offline and print its Section V-B metrics."""

from __future__ import annotations

import json
import sys
from pathlib import Path
from typing import Annotated, Optional

import typer

from common.config import ConfigError, load_config
from common.runtime import fail
from vehicle_interactor.rule import MODES


def load_model(path: Path, hidden: int):
    """A NumpyPolicy from a msgpack model file (EdgeModel, GlobalModel or a checkpoint)."""
    from common.codec import CodecError
    from common.policy import NumpyPolicy
    from common.model_file import read_model_file

    try:
        return NumpyPolicy(read_model_file(path), hidden=hidden)
    except (OSError, CodecError) as exc:
        fail(f"cannot load model {path}: {exc}")


def sim(
    density: Annotated[float, typer.Option(help="veh/lane/hour")] = 900.0,
    mode: Annotated[str, typer.Option(help="rule | model | model+rule")] = "rule",
    duration: Annotated[float, typer.Option(help="simulated seconds")] = 300.0,
    seed: int = 1,
    rule: Annotated[Optional[str], typer.Option(help="paper | default (overrides the config)")] = None,
    model: Annotated[Optional[Path], typer.Option(help="model file for mode model / model+rule")] = None,
    trajectory: Annotated[Optional[Path], typer.Option(help="write a trajectory CSV here")] = None,
    backend: Annotated[str, typer.Option(help="ducf (DUCF's world) | sumo (the vehicles move in SUMO)")] = "ducf",
    junction: Annotated[Optional[str], typer.Option(
        help="--backend sumo only: SUMO's own junction (priority | traffic_light | allway_stop), Krauss, no DUCF control")] = None,
    as_json: Annotated[bool, typer.Option("--json", help="print one JSON object")] = False,
    config: Annotated[Optional[Path], typer.Option(help="TOML config file")] = None,
    set_: Annotated[Optional[list[str]], typer.Option("--set", help="override, e.g. rule.slot_separation=0.5")] = None,
) -> None:
    """Simulate one intersection and print collisions, mean velocity and discomfort."""
    from vehicle_interactor.trajectory import write_trajectory
    from vehicle_interactor.world import World

    overrides = list(set_ or []) + ([f"rule.variant={rule}"] if rule else [])
    try:
        cfg = load_config(config, overrides)
    except ConfigError as exc:
        fail(str(exc))
    if density < 0 or density != density:
        fail(f"--density must be ≥ 0 veh/lane/hour, got {density}")
    if duration <= 0:
        fail(f"--duration must be > 0 s, got {duration}")
    if mode not in MODES:
        fail(f"--mode must be one of {', '.join(MODES)}, got {mode!r}")
    from vehicle_interactor.sumo_backend import BASELINE_JUNCTIONS, SUMO_MODES, check_backend

    check_backend(backend)
    if junction is not None and (backend != "sumo" or junction not in BASELINE_JUNCTIONS):
        fail(f"--junction needs --backend sumo and one of {', '.join(BASELINE_JUNCTIONS)}, got {junction!r}")
    if backend == "sumo" and mode not in SUMO_MODES:
        fail(f"--backend sumo drives --mode {' | '.join(SUMO_MODES)}, got {mode!r}")
    policy = None
    if mode != "rule" and junction is None:
        if model is None:
            fail(f"--mode {mode} needs --model FILE")
        policy = load_model(model, cfg.learning.hidden)
    if trajectory is not None:
        try:
            trajectory.open("w").close()
        except OSError as exc:
            fail(f"cannot write trajectory {trajectory}: {exc.strerror}")
    if backend == "sumo":
        metrics, world = sumo_run(cfg, density, seed, duration, mode, policy, junction, trajectory is not None)
    else:
        world = World(cfg, [density], seed=seed, record_trajectory=trajectory is not None)
        metrics = world.run(duration, mode=mode, model=policy)[0]
    if trajectory is not None:
        write_trajectory(trajectory, world.trajectory, world.vehicle_records())
    report = {"density": density, "mode": junction or mode, "rule": cfg.rule.variant, "seed": seed, "duration": duration,
              "backend": backend, **metrics}
    if as_json:
        typer.echo(json.dumps(report))
        return
    from rich.console import Console
    from rich.table import Table

    table = Table(title=f"ducf sim: {density:g} veh/lane/h, {mode}, rule {cfg.rule.variant}, seed {seed}, {duration:g} s")
    table.add_column("metric")
    table.add_column("value", justify="right")
    for key, value in report.items():
        table.add_row(key, f"{value:.4f}" if isinstance(value, float) else str(value))
    Console(file=sys.stdout).print(table)


def sumo_run(cfg, density: float, seed: int, duration: float, mode: str, policy, junction: str | None, record: bool):
    """One intersection in SUMO (DUCF's control in `mode`, or SUMO's own `junction`): its metrics and the
    closed world (for its trajectory)."""
    from vehicle_interactor.sumo_backend import JunctionWorld, SumoWorld, free_flow_time, with_delays

    if junction is None:
        world = SumoWorld(cfg, [density], seed=seed, record_trajectory=True)
    else:
        world = JunctionWorld(cfg, [density], junction, seed=seed, record_trajectory=True)
    with world:
        world.run(duration, mode=mode, model=policy)
        rows, _ = with_delays(world.sumo_metrics(), world.vehicle_records(), free_flow_time(cfg.world))
    if not record:
        world.trajectory = None
    return rows[0], world
