"""The ``early`` app and what its commands share: usage errors, panels, names of runs."""

from __future__ import annotations

import contextvars
import shlex
import sys
import time
from collections.abc import Callable
from pathlib import Path
from typing import Annotated, Any

import typer
from rich.console import Console

# typer vendors its own click: its parameter sources are not the click package's.
from typer._click.core import ParameterSource

from early import __version__
from early.cli_input import UsageErrorsOnOneLine, whole

app = typer.Typer(
    cls=UsageErrorsOnOneLine,
    help="EARLY: episodic active reinforcement learning from demonstrations.",
    no_args_is_help=True,
    context_settings={"help_option_names": ["-h", "--help"]},
)
console = Console(stderr=True)


def _show_version(value: bool) -> None:
    if value:
        typer.echo(f"early {__version__}")
        raise typer.Exit()


@app.callback()
def _main(
    version: Annotated[
        bool,
        typer.Option(
            "--version",
            help="Print the version and exit.",
            callback=_show_version,
            is_eager=True,
        ),
    ] = False,
) -> None:
    """EARLY: episodic active reinforcement learning from demonstrations."""


# How `early train` runs without --inline. The library cannot import the services
# (early/ never imports services/), so the services' CLI registers the launcher here.
DistributedRunner = Callable[[Any, Path, dict[str, Any], Callable[[Any], None]], dict[str, Any]]
_distributed_runner: DistributedRunner | None = None


def use_distributed_runner(runner: DistributedRunner) -> None:
    """Make ``early train`` without ``--inline`` call ``runner(config, run_dir, options,
    progress)``; without one it trains inline and says so."""
    global _distributed_runner
    _distributed_runner = runner


def distributed_runner() -> DistributedRunner | None:
    return _distributed_runner


# What a usage error is about when `early train`'s checks run for another command (an
# experiment's --train-args of one method): the message says so before naming the flag.
FAILING_FOR: contextvars.ContextVar[str | None] = contextvars.ContextVar(
    "failing_for", default=None
)
# The ctx.meta key that makes `early train` return once every option is checked.
CHECK_ONLY = "early.train.check_only"


def fail(message: str) -> None:
    """A usage error: one line naming the option, exit code 2, before anything is written."""
    if (where := FAILING_FOR.get()) is not None:
        message = f"{where}: {message}"
    console.print(f"[red]error:[/red] {message}", soft_wrap=True, markup=True, highlight=False)
    raise typer.Exit(code=2)


def given(ctx: typer.Context, name: str) -> bool:
    """Whether the user set option ``name``, on the command line or in the --config file."""
    source = ctx.get_parameter_source(name)
    return source in (ParameterSource.COMMANDLINE, ParameterSource.DEFAULT_MAP)


def port_number(text: str) -> int:
    """A TCP port, 0 for one the system picks."""
    value = whole(0)(text)
    if value > 65535:
        raise ValueError(f"not a port: {value}")
    return value


def comma_list(text: str) -> list[str]:
    """``"a, b,,c"`` -> ``["a", "b", "c"]``."""
    return [part.strip() for part in text.split(",") if part.strip()]


def command_line() -> str:
    """This process's command as a user would type it, for a report or a run to cite."""
    return "early " + " ".join(shlex.quote(a) for a in sys.argv[1:])


def default_run_dir(task: str, method: str, seed: int) -> Path:
    stamp = time.strftime("%Y%m%d-%H%M%S")
    return Path("runs") / f"{Path(task).stem}-{method}-{seed}-{stamp}"
