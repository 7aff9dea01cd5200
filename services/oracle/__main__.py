"""``python -m services.oracle --help``: a demonstrator worker as a one-command typer app."""

import typer

from services.oracle.cli import oracle_command

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
app.command()(oracle_command)

if __name__ == "__main__":
    app(prog_name="python -m services.oracle")
