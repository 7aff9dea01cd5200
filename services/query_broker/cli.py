"""``python -m services.query_broker``: the query broker of one run, as a command.

Usage::

    python -m services.query_broker --run run-42 --config runs/run-42/config.json \\
        --run-dir runs/run-42 --connect tcp/127.0.0.1:7447 --request-timeout 30

``--config`` takes a TrainConfig JSON as ``TrainConfig.to_dict()`` writes it, or a run
directory's ``config.json`` (which holds it under ``"config"``).
"""

from __future__ import annotations

from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from services.options import (
    CONNECT_TIMEOUT,
    METRICS_HOST,
    ConnectOption,
    ConnectTimeoutOption,
    ListenOption,
    MetricsHostOption,
    MetricsPortOption,
    OptionalConfigOption,
    RunOption,
    ZenohConfigOption,
    check_names,
    hub_errors,
    read_train_config,
    service_options,
)

if TYPE_CHECKING:
    pass


def broker_command(
    run: RunOption,
    run_dir: Annotated[
        Path, typer.Option(help="The run directory: queries.csv and broker_state.json go here.")
    ],
    connect: ConnectOption = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    config: OptionalConfigOption = None,
    metrics_host: MetricsHostOption = METRICS_HOST,
    metrics_port: MetricsPortOption = 0,
    connect_timeout: ConnectTimeoutOption = CONNECT_TIMEOUT,
    request_timeout: Annotated[
        float, typer.Option(help="Seconds a demonstrator has before a request is resent.")
    ] = 30.0,
    human_timeout: Annotated[
        float,
        typer.Option(help="Seconds a person (a teaching station) has per request."),
    ] = 600.0,
    fallback_after: Annotated[
        float | None,
        typer.Option(
            help="Mixed runs: people first; a planner takes a query pending this many seconds."
        ),
    ] = None,
) -> None:
    """Run the query broker: the EARLY rule, the demo budget, requests and their retries."""
    from services.query_broker.broker import run_broker
    from services.service import setup_logging

    check_names(run=run)
    if request_timeout <= 0:
        raise typer.BadParameter("must be positive", param_hint="--request-timeout")
    if human_timeout <= 0:
        raise typer.BadParameter("must be positive", param_hint="--human-timeout")
    if fallback_after is not None and fallback_after <= 0:
        raise typer.BadParameter("must be positive", param_hint="--fallback-after")
    train_config = read_train_config(config)
    setup_logging()
    options = service_options(
        run, connect, listen, zenoh_config, metrics_host, metrics_port, connect_timeout
    )
    with hub_errors():
        run_broker(
            options,
            train_config,
            run_dir,
            request_timeout,
            human_timeout=human_timeout,
            fallback_after=fallback_after,
        )
