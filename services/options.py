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
import re
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from services.bus import check_chunk

if TYPE_CHECKING:
    from early.config import TrainConfig

# zenoh's endpoints: PROTOCOL/HOST:PORT (IPv6 hosts in brackets), a Unix socket by path.
_ENDPOINT = re.compile(
    r"^(?:(?:tcp|udp|tls|quic|ws|wss)/(?:\[[0-9A-Fa-f:.%\w]+\]|[\w.-]+):(\d{1,5})"
    r"|unixsock-stream/.+)(?:[?#].*)?$"
)


def check_endpoints(endpoints: list[str]) -> list[str]:
    """``--connect``'s values, refused unless each reads as a zenoh endpoint."""
    for endpoint in endpoints:
        match = _ENDPOINT.match(endpoint)
        port = match.group(1) if match else None
        if match is None or (port is not None and not 0 < int(port) < 65536):
            raise typer.BadParameter(
                f"{endpoint!r} is not an endpoint; write PROTOCOL/HOST:PORT, "
                "e.g. tcp/127.0.0.1:7447",
                param_hint="--connect",
            )
    return endpoints


def _positive_seconds(value: float) -> float:
    if not value > 0:
        raise typer.BadParameter(f"must be positive, got {value:g}", param_hint="--connect-timeout")
    return value


RunOption = Annotated[str, typer.Option(help="Run name: every key of the run is early/<run>/...")]
ConnectOption = Annotated[
    list[str],
    typer.Option(
        help="Endpoint of the hub or zenoh router, e.g. tcp/127.0.0.1:7447 (repeat).",
        callback=check_endpoints,
    ),
]
ConnectTimeoutOption = Annotated[
    float,
    typer.Option(
        help="Seconds to keep trying to reach the hub or router before giving up.",
        callback=_positive_seconds,
    ),
]
CONNECT_TIMEOUT = 5.0  # a hub that is up answers at once; one that is not should be said fast


@contextmanager
def hub_errors() -> Iterator[None]:
    """A hub or router that does not answer, as a usage error naming ``--connect``."""
    from services.service import HubUnreachable

    try:
        yield
    except HubUnreachable as err:
        raise typer.BadParameter(str(err), param_hint="--connect") from None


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
    from early.config import TrainConfig
    from early.methods import DISTRIBUTED_METHODS, validate

    if path is None:
        return TrainConfig()
    try:
        data = json.loads(path.read_text())
        if isinstance(data, dict) and isinstance(data.get("config"), dict):
            data = data["config"]  # a run directory's config.json
        config = TrainConfig.from_dict(data)
        validate(config)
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
