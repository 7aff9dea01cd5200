"""The ``learner`` command: one run's learner service.

Usage::

    python -m services.learner --run run-42 --config runs/run-42/train_config.json \\
        --run-dir runs/run-42 --connect tcp/127.0.0.1:7447 --metrics-port 9100

``--config`` takes a TrainConfig JSON as ``TrainConfig.to_dict()`` writes it, or a
run directory's ``config.json`` (which holds it under ``"config"``).
"""

from __future__ import annotations

import dataclasses
from pathlib import Path
from typing import Annotated

import typer

from services.learner.flow import DEFAULT_PUBLISH_EVERY, DEFAULT_TRAIN_AHEAD, DEFAULT_WINDOW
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


def learner_command(
    run: RunOption,
    config: ConfigOption,
    run_dir: Annotated[
        Path, typer.Option(help="The run directory: config, metrics, demos, policy, summary.")
    ],
    connect: ConnectOption = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    metrics_host: MetricsHostOption = METRICS_HOST,
    metrics_port: MetricsPortOption = 0,
    connect_timeout: ConnectTimeoutOption = CONNECT_TIMEOUT,
    utd: Annotated[float, typer.Option(help="SAC updates per env step received.")] = 1.0,
    publish_every: Annotated[
        int, typer.Option(help="Updates between two weights messages.")
    ] = DEFAULT_PUBLISH_EVERY,
    window: Annotated[
        int,
        typer.Option(
            help="Env steps an actor may run ahead of what the learner has trained on: "
            "how stale the data an update sees can be."
        ),
    ] = DEFAULT_WINDOW,
    train_ahead: Annotated[
        int,
        typer.Option(
            help="Updates the learner may run for env steps an actor was granted and has "
            "not yet sent, on the buffer without them (0: each update waits for its step)."
        ),
    ] = DEFAULT_TRAIN_AHEAD,
    task_load_wait: Annotated[
        float,
        typer.Option(
            help="Once training is done, seconds to wait for open teaching sessions' "
            "NASA-TLX forms."
        ),
    ] = 0.0,
    device: Annotated[
        str | None,
        typer.Option(
            help="Where SAC's networks and updates run: cpu, cuda or auto (cuda when there "
            "is one); default: the config's (sac.device).",
            show_default=False,
        ),
    ] = None,
    resume: Annotated[
        bool,
        typer.Option(
            "--resume",
            help="Go on from the run directory's checkpoint.pt (a restarted learner).",
        ),
    ] = False,
) -> None:
    """Train SAC on the transitions and demos of one run; write its run directory."""
    from services.learner.service import check_learner_options, run_learner
    from services.service import setup_logging

    check_names(run=run)
    train_config = read_train_config(config)
    from early.torch_setup import resolve_device

    if device is not None:
        train_config = dataclasses.replace(
            train_config, sac=dataclasses.replace(train_config.sac, device=device)
        )
    try:
        resolve_device(train_config.sac.device)
    except ValueError as err:
        raise typer.BadParameter(str(err), param_hint="--device") from None
    try:
        check_learner_options(utd, publish_every, window, train_ahead)
    except ValueError as err:
        raise typer.BadParameter(str(err)) from None
    setup_logging()
    options = service_options(
        run, connect, listen, zenoh_config, metrics_host, metrics_port, connect_timeout
    )
    with hub_errors():
        run_learner(
            options,
            train_config,
            run_dir,
            utd=utd,
            publish_every=publish_every,
            window=window,
            task_load_wait=task_load_wait,
            train_ahead=train_ahead,
            resume=resume,
        )


def main() -> None:
    app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
    app.command()(learner_command)
    app()
