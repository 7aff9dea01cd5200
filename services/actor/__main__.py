"""``python -m services.actor --help``: the actor service as a one-command typer app."""

from services.actor.cli import main

main()
