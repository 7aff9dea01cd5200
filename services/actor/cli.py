"""The ``actor`` command: one actor of a run.

Usage::

    python -m services.actor --run run-42 --config runs/run-42/train_config.json \\
        --connect tcp/127.0.0.1:7447 --actor-id a0

Without ``--seed`` the actor's seed comes from the run's seed and the actor id,
so every actor of a run explores differently and a rerun repeats it.
"""

from __future__ import annotations

import os
from typing import Annotated

import typer

from services.options import (
    CONNECT_TIMEOUT,
    METRICS_HOST,
    ConfigOption,
    ConnectOption,
    ConnectTimeoutOption,
    ListenOption,
    MetricsHostOption,
    MetricsPortOption,
    RunOption,
    ZenohConfigOption,
    check_names,
    hub_errors,
    read_train_config,
    service_options,
)


def actor_command(
    run: RunOption,
    config: ConfigOption,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    actor_id: Annotated[
        str | None, typer.Option(help="This actor's id in the run; default a<pid>.")
    ] = None,
    seed: Annotated[
        int | None, typer.Option(help="Seed of the env and the policy; default from run and id.")
    ] = None,
    metrics_host: MetricsHostOption = METRICS_HOST,
    metrics_port: MetricsPortOption = 0,
    connect_timeout: ConnectTimeoutOption = CONNECT_TIMEOUT,
) -> None:
    """Roll out episodes for the run's learner, within its credit, until the run is done."""
    from services.actor.episodes import actor_seed
    from services.actor.service import run_actor
    from services.service import setup_logging

    actor_id = actor_id or f"a{os.getpid()}"
    check_names(run=run, actor_id=actor_id)
    train_config = read_train_config(config)
    setup_logging()
    options = service_options(
        run, connect, listen, zenoh_config, metrics_host, metrics_port, connect_timeout
    )
    if seed is None:
        seed = actor_seed(train_config.seed, actor_id)
    with hub_errors():
        run_actor(options, train_config, actor_id, seed)


def main() -> None:
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(actor_command)
    app()
