"""The ``learner`` command: one run's learner service.

Usage::

    python -m services.learner --run run-42 --config runs/run-42/train_config.json \\
        --run-dir runs/run-42 --connect tcp/127.0.0.1:7447 --metrics-port 9100

``--config`` takes a TrainConfig JSON as ``TrainConfig.to_dict()`` writes it, or a
run directory's ``config.json`` (which holds it under ``"config"``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

if TYPE_CHECKING:
    from early.train import TrainConfig


def read_train_config(path: Path) -> TrainConfig:
    """The TrainConfig in ``path`` (bare, or under ``"config"``); a usage error if it is bad."""
    from early.train import TrainConfig

    try:
        data = json.loads(path.read_text())
        if isinstance(data, dict) and isinstance(data.get("config"), dict):
            data = data["config"]
        config = TrainConfig.from_dict(data)
        config.validate()
    except (OSError, ValueError, TypeError, AttributeError) as err:
        raise typer.BadParameter(f"{path}: {err}", param_hint="--config") from None
    return config


def learner_command(
    run: Annotated[str, typer.Option(help="Run name: every key of the run is early/<run>/...")],
    config: Annotated[Path, typer.Option(help="TrainConfig JSON (or a run's config.json).")],
    run_dir: Annotated[
        Path, typer.Option(help="The run directory: config, metrics, demos, policy, summary.")
    ],
    connect: Annotated[
        list[str],
        typer.Option(help="Endpoint of the hub or zenoh router, e.g. tcp/127.0.0.1:7447 (repeat)."),
    ],
    metrics_port: Annotated[
        int, typer.Option(help="Port of the Prometheus /metrics page; 0 picks a free one.")
    ] = 0,
    utd: Annotated[float, typer.Option(help="SAC updates per env step received.")] = 1.0,
    publish_every: Annotated[int, typer.Option(help="Updates between two weights messages.")] = 100,
    window: Annotated[
        int,
        typer.Option(
            help="Env steps an actor may run ahead of what the learner has trained on "
            "(at least one episode)."
        ),
    ] = 1000,
) -> None:
    """Train SAC on the transitions and demos of one run; write its run directory."""
    from services.bus import check_chunk
    from services.learner.service import check_learner_options, run_learner
    from services.service import ServiceOptions, setup_logging

    try:
        check_chunk("run name", run)
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="--run") from None
    train_config = read_train_config(config)
    try:
        check_learner_options(train_config, utd, publish_every, window)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    setup_logging()
    options = ServiceOptions(run=run, connect=list(connect), metrics_port=metrics_port)
    run_learner(options, train_config, run_dir, utd=utd, publish_every=publish_every, window=window)


def main() -> None:
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(learner_command)
    app()
