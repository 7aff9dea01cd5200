"""``python -m services`` runs the full ``early`` command (library and services)."""

from services.cli import app

app()
