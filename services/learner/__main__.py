"""``python -m services.learner --help``: the learner service as a one-command typer app."""

from services.learner.cli import main

main()
