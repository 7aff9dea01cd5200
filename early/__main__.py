"""``python -m early`` runs the CLI, like the ``early`` console script."""

from early.cli import app

app()
