"""The ``early`` command line: one typer app for training, evaluation and services.

Each command lives in its own module; this one puts them on the shared app::

    early train --task nav-1 --inline     # early/cli/train.py
    early eval RUN_DIR                    # early/cli/evaluate.py
    early experiment --out grid           # early/cli/experiment.py
    early report RUN_DIR...               # early/cli/report.py

The services add their commands (and the distributed launcher, through
:func:`use_distributed_runner`) in ``services.cli``.
"""

from __future__ import annotations

from early.cli.evaluate import evaluate
from early.cli.experiment import check_train_args, experiment
from early.cli.progress import TrainProgress
from early.cli.report import report
from early.cli.shared import app, console, use_distributed_runner
from early.cli.train import train

# In the order `early --help` lists them.
app.command(epilog="Step counts may be written 100000, 100_000 or 1e5.")(train)
app.command("eval")(evaluate)
app.command()(experiment)
app.command()(report)

__all__ = ["TrainProgress", "app", "check_train_args", "console", "main", "use_distributed_runner"]


def main() -> None:
    app()
