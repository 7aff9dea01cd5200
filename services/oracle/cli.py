"""``python -m services.oracle``: one demonstrator of a run, as a command.

Usage::

    python -m services.oracle --kind rrt --run run-42 --config runs/run-42/config.json \\
        --worker-id rrt-0 --connect tcp/127.0.0.1:7447
    python -m services.oracle --kind human --run run-42 --config runs/run-42/config.json \\
        --connect tcp/127.0.0.1:7447 --port 0      # prints the page's URL with its token

``--kind rrt`` is the RRT* planner; ``--kind human`` a teaching station, a web page where a
person drives the demos (:mod:`services.teaching`). Both take the same requests and send
the same demos; a station's worker id starts with ``human`` (the broker gives people
longer to answer, and prefers them in mixed runs).
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Annotated

import typer

from services.options import (
    CONNECT_TIMEOUT,
    METRICS_HOST,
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

KINDS = ("rrt", "human")
MODES = ("auto", "guided", "unguided")


def oracle_command(
    run: RunOption,
    connect: ConnectOption = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    kind: Annotated[
        str, typer.Option(help="What answers requests: rrt (the RRT* planner) or human.")
    ] = "rrt",
    config: Annotated[
        Path | None,
        typer.Option(help="TrainConfig JSON (or a run's config.json): task, seed, oracle."),
    ] = None,
    worker_id: Annotated[
        str | None,
        typer.Option(help="This worker's id on the bus; default <kind>-<pid>."),
    ] = None,
    metrics_host: MetricsHostOption = METRICS_HOST,
    metrics_port: MetricsPortOption = 0,
    connect_timeout: ConnectTimeoutOption = CONNECT_TIMEOUT,
    min_seconds: Annotated[
        float, typer.Option(help="rrt: hold each answer at least this long (a slow teacher).")
    ] = 0.0,
    port: Annotated[
        int, typer.Option(help="human: the station's web port; 0 picks a free one.")
    ] = 0,
    host: Annotated[
        str,
        typer.Option(help="human: the address to serve on (0.0.0.0 for other machines)."),
    ] = "127.0.0.1",
    mode: Annotated[
        str,
        typer.Option(
            help="human: guided (drive from the queried start), unguided (click a start), "
            "or auto (unguided for demo-then-train methods such as sac-lfd)."
        ),
    ] = "auto",
    teach_rate: Annotated[
        float, typer.Option(help="human: env steps per second while a person drives.")
    ] = 10.0,
    steps_per_second: Annotated[
        float | None,
        typer.Option(hidden=True, help="The former name of --teach-rate (deprecated)."),
    ] = None,
    grace: Annotated[
        float,
        typer.Option(help="human: seconds the station stays available after its page closes."),
    ] = 5.0,
    tls_cert: Annotated[
        Path | None,
        typer.Option(
            help="human: a PEM certificate; with --tls-key the page is served over HTTPS.",
            exists=True,
            dir_okay=False,
            show_default=False,
        ),
    ] = None,
    tls_key: Annotated[
        Path | None,
        typer.Option(
            help="human: the certificate's PEM private key.",
            exists=True,
            dir_okay=False,
            show_default=False,
        ),
    ] = None,
) -> None:
    """Run a demonstrator: answer demo requests until SIGTERM."""
    if kind not in KINDS:  # checked first: no reason to load torch and OMPL to say no
        raise typer.BadParameter(
            f"{kind!r} is not a demonstrator kind; choose {', '.join(KINDS)}", param_hint="--kind"
        )
    ident = worker_id or f"{kind}-{os.getpid()}"
    check_names(run=run, worker_id=ident)
    if min_seconds < 0:
        raise typer.BadParameter("must not be negative", param_hint="--min-seconds")
    if kind == "human":
        if mode not in MODES:
            raise typer.BadParameter(f"choose {', '.join(MODES)}", param_hint="--mode")
        if steps_per_second is not None:
            # One name per setting, as on `early train`; the old one still reads for now.
            typer.echo("note: --steps-per-second is now --teach-rate", err=True)
            teach_rate = steps_per_second
        if teach_rate <= 0:
            raise typer.BadParameter("must be positive", param_hint="--teach-rate")
        if grace < 0:
            raise typer.BadParameter("must not be negative", param_hint="--grace")
        if not 0 <= port <= 65535:
            raise typer.BadParameter("not a port", param_hint="--port")
        if (tls_cert is None) != (tls_key is None):
            raise typer.BadParameter("give both or neither", param_hint="--tls-cert/--tls-key")
    elif tls_cert is not None or tls_key is not None:
        raise typer.BadParameter("an option of --kind human", param_hint="--tls-cert/--tls-key")
    train_config = read_train_config(config)

    from services.service import setup_logging

    setup_logging()
    options = service_options(
        run, connect, listen, zenoh_config, metrics_host, metrics_port, connect_timeout
    )
    if kind == "human":
        from services.teaching.server import run_station

        guided = None if mode == "auto" else mode == "guided"
        with hub_errors():
            run_station(
                options,
                train_config,
                ident,
                host=host,
                port=port,
                guided=guided,
                rate=teach_rate,
                grace=grace,
                tls=None if tls_cert is None or tls_key is None else (tls_cert, tls_key),
            )
        return

    from services.oracle.rrt_worker import run_rrt_worker

    with hub_errors():
        run_rrt_worker(options, train_config, ident, min_seconds)
