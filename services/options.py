"""The command-line pieces every service command shares: its options and their checks.

Each ``early <service>`` command declares its options with these types, so the
same option reads and checks the same way everywhere::

    def learner_command(run: RunOption, config: ConfigOption, connect: ConnectOption = None,
                        listen: ListenOption = None, zenoh_config: ZenohConfigOption = None,
                        metrics_host: MetricsHostOption = "127.0.0.1",
                        metrics_port: MetricsPortOption = 0,
                        connect_timeout: ConnectTimeoutOption = CONNECT_TIMEOUT) -> None:
        check_names(run=run)
        train_config = read_train_config(config)
        options = service_options(run, connect, listen, zenoh_config, metrics_host,
                                  metrics_port, connect_timeout)
"""

from __future__ import annotations

import json
from collections.abc import Iterator
from contextlib import contextmanager
from pathlib import Path
from typing import TYPE_CHECKING, Annotated

import typer

from early.cli_input import zenoh_endpoint
from services.bus import check_chunk

if TYPE_CHECKING:
    from early.config import TrainConfig
    from services.service import ServiceOptions


def check_endpoints(endpoints: list[str] | None) -> list[str]:
    """``--connect``'s values, refused unless each reads as a zenoh endpoint."""
    return _endpoints(endpoints, "--connect")


def _check_listen(endpoints: list[str] | None) -> list[str]:
    return _endpoints(endpoints, "--listen")


def _endpoints(endpoints: list[str] | None, param_hint: str) -> list[str]:
    endpoints = list(endpoints or [])
    for endpoint in endpoints:
        try:
            zenoh_endpoint(endpoint)
        except ValueError as err:
            raise typer.BadParameter(str(err), param_hint=param_hint) from None
    return endpoints


def _positive_seconds(value: float) -> float:
    if not value > 0:
        raise typer.BadParameter(f"must be positive, got {value:g}", param_hint="--connect-timeout")
    return value


RunOption = Annotated[str, typer.Option(help="Run name: every key of the run is early/<run>/...")]
ConnectOption = Annotated[
    list[str] | None,
    typer.Option(
        metavar="ENDPOINT",
        help="Endpoint of the hub or zenoh router, e.g. tcp/127.0.0.1:7447 (repeat); "
        "default: the --zenoh-config file's.",
        callback=check_endpoints,
        show_default=False,
    ),
]
ListenOption = Annotated[
    list[str] | None,
    typer.Option(
        metavar="ENDPOINT",
        help="Endpoint to listen on as well, e.g. tcp/0.0.0.0:7450 (repeat): others may "
        "connect to this process.",
        callback=_check_listen,
        show_default=False,
    ),
]
ZenohConfigOption = Annotated[
    Path | None,
    typer.Option(
        help="A zenoh JSON5 config (TLS, timeouts, ...); the options here go over it.",
        exists=True,
        dir_okay=False,
        show_default=False,
    ),
]
MetricsHostOption = Annotated[
    str,
    typer.Option(help="Address of the /metrics page (0.0.0.0 for a Prometheus elsewhere)."),
]
METRICS_HOST = "127.0.0.1"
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


def service_options(
    run: str,
    connect: list[str] | None,
    listen: list[str] | None,
    zenoh_config: Path | None,
    metrics_host: str,
    metrics_port: int,
    connect_timeout: float,
) -> ServiceOptions:
    """:meth:`ServiceOptions.from_cli`, with what zenoh cannot use as a usage error."""
    from services.service import ServiceOptions

    options = ServiceOptions.from_cli(
        run,
        connect or [],
        listen or [],
        zenoh_config,
        metrics_host,
        metrics_port,
        connect_timeout,
    )
    try:
        options.bus_config()
    except ValueError as err:
        hint = "--zenoh-config" if zenoh_config and str(err).startswith(str(zenoh_config)) else None
        raise typer.BadParameter(str(err), param_hint=hint or "--connect") from None
    return options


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
