"""``python -m services.oracle``: one demonstrator worker of a run, as a command.

Usage::

    python -m services.oracle --kind rrt --run run-42 --config runs/run-42/config.json \\
        --worker-id rrt-0 --connect tcp/127.0.0.1:7447

``--kind rrt`` is the RRT* planner, the only kind so far; the human teaching station
will come in as ``--kind human`` behind the same requests and demos.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from services.options import (
    ConnectOption,
    MetricsPortOption,
    RunOption,
    check_names,
    read_train_config,
)

if TYPE_CHECKING:
    pass

KINDS = ("rrt",)


def oracle_command(
    run: RunOption,
    connect: ConnectOption,
    kind: Annotated[str, typer.Option(help="What answers requests: rrt (the RRT* planner).")] = (
        "rrt"
    ),
    config: Annotated[
        Path | None,
        typer.Option(help="TrainConfig JSON (or a run's config.json): task, seed, oracle."),
    ] = None,
    worker_id: Annotated[
        str | None, typer.Option(help="This worker's id on the bus; default rrt-<pid>.")
    ] = None,
    metrics_port: MetricsPortOption = 0,
    min_seconds: Annotated[
        float, typer.Option(help="Hold each answer at least this long (a slow teacher).")
    ] = 0.0,
) -> None:
    """Run a demonstrator worker: answer demo requests until SIGTERM."""
    if kind not in KINDS:  # checked first: no reason to load torch and OMPL to say no
        raise typer.BadParameter(
            f"{kind!r} is not a demonstrator kind this version has; choose {', '.join(KINDS)}"
            + (" (the human teaching station is not built yet)" if kind == "human" else ""),
            param_hint="--kind",
        )
    ident = worker_id or f"{kind}-{os.getpid()}"
    check_names(run=run, worker_id=ident)
    if min_seconds < 0:
        raise typer.BadParameter("must not be negative", param_hint="--min-seconds")
    train_config = read_train_config(config)

    from services.oracle.rrt_worker import run_rrt_worker
    from services.service import ServiceOptions, setup_logging

    setup_logging()
    options = ServiceOptions(run=run, connect=list(connect), metrics_port=metrics_port)
    run_rrt_worker(options, train_config, ident, min_seconds)
