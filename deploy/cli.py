"""The `ducf` command: gathers each tier's commands into one typer app (the composition root)."""

from __future__ import annotations

import typer

from cloud_aggregator.cli import aggregator
from deploy.chaos import chaos
from deploy.commands import eval_, router, status, up
from edge_trainer.cli import trainer
from experiments.cli import experiment
from vehicle_interactor.cli import vehicle
from vehicle_interactor.sim_cli import sim

app = typer.Typer(add_completion=False, no_args_is_help=True, help="DUCF: density-aware federated imitation learning over Zenoh.")
for command in (up, sim, vehicle, trainer, aggregator, router, status, chaos, experiment):
    app.command()(command)
app.command("eval")(eval_)


@app.callback()
def _root() -> None:
    """DUCF: density-aware federated imitation learning over Zenoh."""


def main() -> None:  # pragma: no cover - console entry
    app()


if __name__ == "__main__":
    main()
