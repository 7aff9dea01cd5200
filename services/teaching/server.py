"""Run a teaching station as a process: the bus runtime, uvicorn, and the URL to open.

::

    run_station(ServiceOptions(run="run-42", connect=["tcp/127.0.0.1:7447"]),
                TrainConfig(task="nav-1"), station_id="human-0", port=0)   # until SIGTERM
    # prints: teaching station human-0: http://127.0.0.1:41234/?token=Qm9...

The token comes from ``EARLY_TEACHING_TOKEN`` when set (the launcher sets it, so the
token never shows in a process list or ``services.json``), else a fresh random one.
"""

from __future__ import annotations

import logging
import os
import secrets
import socket
import sys

import uvicorn

from early.config import TrainConfig
from services.service import ServiceOptions, ServiceRuntime
from services.teaching.app import create_app
from services.teaching.station import TeachingStation

log = logging.getLogger(__name__)

TOKEN_ENV = "EARLY_TEACHING_TOKEN"


def station_token() -> str:
    """``$EARLY_TEACHING_TOKEN``, or 32 random bytes as URL-safe text."""
    token = os.environ.get(TOKEN_ENV, "").strip()
    return token or secrets.token_urlsafe(32)


def station_url(host: str, port: int, token: str) -> str:
    """The address a person opens; a wildcard host is shown as this machine's name."""
    shown = socket.gethostname() if host in ("0.0.0.0", "::", "") else host
    if ":" in shown:  # an IPv6 literal
        shown = f"[{shown}]"
    return f"http://{shown}:{port}/?token={token}"


def bind(host: str, port: int) -> socket.socket:
    """The listening socket, bound here so that port 0 gives a port we can print."""
    family = socket.AF_INET6 if ":" in host else socket.AF_INET
    sock = socket.socket(family, socket.SOCK_STREAM)
    sock.setsockopt(socket.SOL_SOCKET, socket.SO_REUSEADDR, 1)
    sock.bind((host, port))
    sock.set_inheritable(True)
    return sock


def run_station(
    options: ServiceOptions,
    config: TrainConfig,
    station_id: str,
    *,
    host: str = "127.0.0.1",
    port: int = 0,
    guided: bool | None = None,
    rate: float = 10.0,
    grace: float = 5.0,
) -> None:
    """Serve the station's page and answer requests through it until SIGTERM or SIGINT."""
    token = station_token()
    sock = bind(host, port)
    with ServiceRuntime(options, role="teaching", ident=station_id) as runtime:
        station = TeachingStation(
            runtime, config, station_id, token, guided=guided, rate=rate, grace=grace
        )
        server = uvicorn.Server(
            uvicorn.Config(
                create_app(station),
                log_config=None,  # ours (setup_logging)
                access_log=False,  # request lines would carry the token
                ws="websockets-sansio",
                lifespan="on",
                timeout_graceful_shutdown=3,
            )
        )
        url = station_url(host, int(sock.getsockname()[1]), token)
        mode = "guided" if station.guided else "unguided: click a start, then drive"
        print(f"teaching station {station_id} ({mode}): {url}", flush=True)
        sys.stdout.flush()
        log.info("teaching station %s serving on port %d", station_id, sock.getsockname()[1])
        try:
            server.run(sockets=[sock])
        finally:
            runtime.stopping.set()
            sock.close()
