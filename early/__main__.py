"""``python -m early`` runs the CLI exactly as the ``early`` console script does.

The console script's app is the services' one (``services.cli``), which also
registers the launcher that ``early train`` uses without ``--inline``. Running
the library's app alone would quietly train inline instead, so the entry point
takes the full app whenever the services are installed beside the library.
"""

try:
    from services.cli import app
except ImportError:  # the library on its own: only --inline runs exist
    from early.cli import app

app()
