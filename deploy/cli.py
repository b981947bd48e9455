"""The `ducf` command: the composition root that gathers each tier's commands into one typer app.

A subcommand's module is imported only when that subcommand runs (``LazyCommands``), so a daemon's start
imports its own tier and ``common/`` and nothing else: ``ducf vehicle`` loads neither torch nor the
experiments, and runs in an image that has neither. A command whose packages an installation lacks
(``ducf trainer`` in the lean image: no torch) is left out of ``ducf --help`` and, when called anyway,
says what is missing and exits 2.
"""

from __future__ import annotations

import importlib
import importlib.util
from dataclasses import dataclass

import typer
from typer.core import TyperGroup


@dataclass(frozen=True)
class CommandSpec:
    """Where a subcommand lives and what it needs installed (top-level modules, checked without importing)."""

    module: str
    attr: str
    needs: tuple[str, ...] = ()
    hint: str = "the lean image has no trainer: use the trainer image, or `pip install ducf` in full"

    def missing(self) -> list[str]:
        return [name for name in (self.module.split(".")[0], *self.needs) if importlib.util.find_spec(name) is None]


#: every subcommand, in the order ``ducf --help`` lists them
COMMANDS: dict[str, CommandSpec] = {
    "up": CommandSpec("deploy.commands", "up", ("edge_trainer", "cloud_aggregator", "vehicle_interactor", "torch")),
    "sim": CommandSpec("vehicle_interactor.sim_cli", "sim"),
    "vehicle": CommandSpec("vehicle_interactor.cli", "vehicle"),
    "trainer": CommandSpec("edge_trainer.cli", "trainer", ("torch",)),
    "aggregator": CommandSpec("cloud_aggregator.cli", "aggregator"),
    "router": CommandSpec("deploy.commands", "router"),
    "status": CommandSpec("deploy.commands", "status"),
    "health": CommandSpec("deploy.health", "health"),
    "keys": CommandSpec("deploy.keys", "keys"),
    "chaos": CommandSpec("deploy.chaos", "chaos"),
    "experiment": CommandSpec("experiments.cli", "experiment", ("edge_trainer", "torch", "matplotlib")),
    "eval": CommandSpec("deploy.commands", "eval_", ("vehicle_interactor",)),
    "export": CommandSpec("deploy.export", "export", ("onnx",), "pip install 'ducf[onnx]'"),
    "dashboard": CommandSpec("deploy.dashboard.cli", "dashboard", ("starlette", "uvicorn", "websockets", "vehicle_interactor"),
                             "pip install 'ducf[dashboard]'"),
}


def _single(name: str, function, **settings):
    """A typer function as the command object a group hands out (typer's own, whichever click it uses)."""
    single = typer.Typer(add_completion=False)
    single.command(name, **settings)(function)
    return typer.main.get_command(single)


def _missing_command(name: str, missing: list[str]):
    """Stands in for a command this installation cannot run: one line saying why, exit 2."""

    def refuse(ctx: typer.Context) -> None:
        typer.echo(f"ducf {name} needs {', '.join(missing)}, which this installation lacks ({COMMANDS[name].hint})", err=True)
        raise typer.Exit(2)

    return _single(name, refuse, hidden=True, add_help_option=False,
                   context_settings={"ignore_unknown_options": True, "allow_extra_args": True})


class LazyCommands(TyperGroup):
    """A typer group whose subcommands are imported on first use (see the module docstring)."""

    def list_commands(self, ctx) -> list[str]:
        return [name for name, spec in COMMANDS.items() if not spec.missing()]

    def get_command(self, ctx, cmd_name: str):
        spec = COMMANDS.get(cmd_name)
        if spec is None:
            return None
        missing = spec.missing()
        if missing:
            return _missing_command(cmd_name, missing)
        return _single(cmd_name, getattr(importlib.import_module(spec.module), spec.attr))


app = typer.Typer(cls=LazyCommands, add_completion=False, no_args_is_help=True,
                  help="DUCF: density-aware federated imitation learning over Zenoh.")


@app.callback()
def _root() -> None:
    """DUCF: density-aware federated imitation learning over Zenoh."""


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":
    main()
