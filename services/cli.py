"""The whole ``early`` command: the library's commands plus one command per service.

``early train`` without ``--inline`` runs the embedded distributed system; the
services are also started one by one, on one machine or many::

    early learner --run R --config cfg.json --run-dir runs/R --connect tcp/10.0.0.1:7447
    early actor   --run R --config cfg.json --connect tcp/10.0.0.1:7447
"""

from __future__ import annotations

import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer

from early.cli import app, console, use_distributed_runner
from services.actor.cli import actor_command
from services.learner.cli import learner_command
from services.options import ListenOption, ZenohConfigOption, check_endpoints, service_options
from services.oracle.cli import oracle_command
from services.query_broker.cli import broker_command


def _run_distributed(
    config: Any, run_dir: Path, options: dict[str, Any], progress: Callable[[Any], None]
) -> dict[str, Any]:
    from services.launcher import EmbeddedOptions, LaunchError, run_embedded

    try:
        return run_embedded(config, run_dir, EmbeddedOptions(**options), progress)
    except LaunchError as error:
        console.print(f"[red]error:[/red] {error}", soft_wrap=True, highlight=False)
        raise typer.Exit(code=1) from None


use_distributed_runner(_run_distributed)
app.command("learner")(learner_command)
app.command("actor")(actor_command)
app.command("broker")(broker_command)
app.command("oracle")(oracle_command)


@app.command("status")
def status_command(
    run_dir: Annotated[
        Path | None, typer.Argument(help="An embedded run's directory (its services.json).")
    ] = None,
    connect: Annotated[
        list[str] | None,
        typer.Option(
            metavar="ENDPOINT",
            help="A router or hub endpoint to look at a run from the bus alone.",
            callback=check_endpoints,
            show_default=False,
        ),
    ] = None,
    listen: ListenOption = None,
    zenoh_config: ZenohConfigOption = None,
    run: Annotated[
        str | None, typer.Option(help="The run's name on the bus (with --connect).")
    ] = None,
    as_json: Annotated[bool, typer.Option("--json", help="Print one JSON object.")] = False,
    watch: Annotated[bool, typer.Option(help="Keep the view on screen, refreshed.")] = False,
    every: Annotated[float, typer.Option(help="Seconds between refreshes (--watch).")] = 2.0,
) -> None:
    """Show what a running system is doing: services, learner, queries (see services/status.py)."""
    from rich.console import Console
    from rich.live import Live

    from services.status import observe_remote, observe_run, render

    def refuse(message: str) -> None:
        typer.echo(f"error: {message}", err=True)  # one line, unwrapped, for scripts too
        raise typer.Exit(2)

    on_bus = bool(connect or listen or zenoh_config)
    if (run_dir is None) == (not on_bus):
        refuse("give a RUN_DIR, or --connect ENDPOINT (or --zenoh-config FILE) with --run NAME")
    if on_bus and not run:
        refuse("--connect needs --run NAME (the run's name on the bus)")
    if run_dir is not None and not run_dir.is_dir():
        refuse(f"RUN_DIR {run_dir} is not a directory")
    if every <= 0:
        refuse(f"--every must be positive, got {every}")

    bus = None
    if on_bus:
        bus = service_options(str(run), connect, listen, zenoh_config, "", 0, 0).bus_config()

    def observe() -> Any:
        if bus is None:
            assert run_dir is not None
            return observe_run(run_dir)
        return observe_remote(str(run), bus)

    if as_json and not watch:
        print(observe().to_json())
        return
    console = Console()
    if not console.is_terminal:
        console = Console(width=140)  # a pipe's 80 columns would wrap the table's names
    if not watch:
        console.print(render(observe()))
        return
    with Live(render(observe()), console=console, refresh_per_second=4) as live:
        try:
            while True:
                time.sleep(every)
                live.update(render(observe()))
        except KeyboardInterrupt:
            pass


__all__ = ["app"]
