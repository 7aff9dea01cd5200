"""The command-line pieces every service command shares: its options and their checks.

Each ``early <service>`` command declares its options with these types, so the
same option reads and checks the same way everywhere::

    def learner_command(run: RunOption, config: ConfigOption, connect: ConnectOption,
                        metrics_port: MetricsPortOption = 0) -> None:
        check_names(run=run)
        train_config = read_train_config(config)
"""

from __future__ import annotations

import json
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from services.bus import check_chunk

if TYPE_CHECKING:
    from early.train import TrainConfig

RunOption = Annotated[str, typer.Option(help="Run name: every key of the run is early/<run>/...")]
ConnectOption = Annotated[
    list[str],
    typer.Option(help="Endpoint of the hub or zenoh router, e.g. tcp/127.0.0.1:7447 (repeat)."),
]
MetricsPortOption = Annotated[
    int, typer.Option(help="Port of the Prometheus /metrics page; 0 picks a free one.")
]
ConfigOption = Annotated[Path, typer.Option(help="TrainConfig JSON (or a run's config.json).")]
OptionalConfigOption = Annotated[
    Path | None,
    typer.Option(help="TrainConfig JSON (or a run's config.json); default: the defaults."),
]


def read_train_config(path: Path | None) -> TrainConfig:
    """The TrainConfig in ``path`` (bare, or under ``"config"``); the defaults for ``None``.

    A file that cannot be used is a usage error naming ``--config``.
    """
    from early.train import DISTRIBUTED_METHODS, TrainConfig

    if path is None:
        return TrainConfig()
    try:
        data = json.loads(path.read_text())
        if isinstance(data, dict) and isinstance(data.get("config"), dict):
            data = data["config"]  # a run directory's config.json
        config = TrainConfig.from_dict(data)
        config.validate()
    except (OSError, ValueError, TypeError, AttributeError) as err:
        raise typer.BadParameter(f"{path}: {err}", param_hint="--config") from None
    if config.method not in DISTRIBUTED_METHODS:
        # Otherwise a learner would quietly train SAC for, say, bc.
        raise typer.BadParameter(
            f"{path}: the services run {', '.join(DISTRIBUTED_METHODS)}; "
            f"train {config.method} with `early train --inline`",
            param_hint="--config",
        )
    return config


def check_names(**names: str) -> None:
    """Usage errors for names that cannot be part of a key (``run="a/b"`` names ``--run``)."""
    for option, value in names.items():
        try:
            check_chunk(option.replace("_", " "), value)
        except ValueError as err:
            raise typer.BadParameter(str(err), param_hint=f"--{option.replace('_', '-')}") from None
