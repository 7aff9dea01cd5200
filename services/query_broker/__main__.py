"""``python -m services.query_broker --help``: the broker as a one-command typer app."""

import typer

from services.query_broker.cli import broker_command

app = typer.Typer(add_completion=False, pretty_exceptions_enable=False)
app.command()(broker_command)

if __name__ == "__main__":
    app(prog_name="python -m services.query_broker")
