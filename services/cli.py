"""The whole ``early`` command: the library's commands plus one command per service.

``early train`` without ``--inline`` runs the embedded distributed system; the
services are also started one by one, on one machine or many::

    early learner --run R --config cfg.json --run-dir runs/R --connect tcp/10.0.0.1:7447
    early actor   --run R --config cfg.json --connect tcp/10.0.0.1:7447
"""

from __future__ import annotations

from collections.abc import Callable
from pathlib import Path
from typing import Any

import early.cli as early_cli
from early.cli import app
from services.actor.cli import actor_command
from services.learner.cli import learner_command
from services.oracle.cli import oracle_command
from services.query_broker.cli import broker_command


def _run_distributed(
    config: Any, run_dir: Path, options: dict[str, Any], progress: Callable[[Any], None]
) -> dict[str, Any]:
    from services.launcher import EmbeddedOptions, run_embedded

    return run_embedded(config, run_dir, EmbeddedOptions(**options), progress)


early_cli.DISTRIBUTED_RUNNER = _run_distributed
app.command("learner")(learner_command)
app.command("actor")(actor_command)
app.command("broker")(broker_command)
app.command("oracle")(oracle_command)

__all__ = ["app"]
