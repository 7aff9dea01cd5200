"""``python -m services.query_broker``: the query broker of one run, as a command.

Usage::

    python -m services.query_broker --run run-42 --config runs/run-42/config.json \\
        --run-dir runs/run-42 --connect tcp/127.0.0.1:7447 --request-timeout 30

``--config`` takes a TrainConfig JSON as ``TrainConfig.to_dict()`` writes it, or a run
directory's ``config.json`` (which holds it under ``"config"``).
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from services.bus import check_chunk

if TYPE_CHECKING:
    from early.train import TrainConfig


def read_train_config(path: Path | None) -> TrainConfig:
    """The TrainConfig in ``path`` (bare, or under ``"config"``); the defaults for ``None``."""
    from early.train import TrainConfig

    if path is None:
        return TrainConfig()
    try:
        data = json.loads(path.read_text())
        if isinstance(data.get("config"), dict):  # a run directory's config.json
            data = data["config"]
        config = TrainConfig.from_dict(data)
        config.validate()
    except (OSError, ValueError, TypeError, AttributeError) as err:
        raise typer.BadParameter(f"{path}: {err}", param_hint="--config") from None
    return config


def broker_command(
    run: Annotated[str, typer.Option(help="Run name: every key of the run is early/<run>/...")],
    run_dir: Annotated[
        Path, typer.Option(help="The run directory: queries.csv and broker_state.json go here.")
    ],
    connect: Annotated[
        list[str],
        typer.Option(help="Endpoint of the hub or zenoh router, e.g. tcp/127.0.0.1:7447 (repeat)."),
    ],
    config: Annotated[
        Path | None,
        typer.Option(help="TrainConfig JSON (or a run's config.json); default: the defaults."),
    ] = None,
    metrics_port: Annotated[
        int, typer.Option(help="Port of the Prometheus /metrics page; 0 picks a free one.")
    ] = 0,
    request_timeout: Annotated[
        float, typer.Option(help="Seconds a demonstrator has before a request is resent.")
    ] = 30.0,
) -> None:
    """Run the query broker: the EARLY rule, the demo budget, requests and their retries."""
    from services.query_broker.broker import run_broker
    from services.service import ServiceOptions, setup_logging

    try:
        check_chunk("run name", run)
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="--run") from None
    if request_timeout <= 0:
        raise typer.BadParameter("must be positive", param_hint="--request-timeout")
    train_config = read_train_config(config)
    setup_logging()
    options = ServiceOptions(run=run, connect=list(connect), metrics_port=metrics_port)
    run_broker(options, train_config, run_dir, request_timeout)
