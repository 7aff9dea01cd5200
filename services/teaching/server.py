"""Run a teaching station as a process: the bus runtime, uvicorn, and the URL to open.

::

    run_station(ServiceOptions(run="run-42", connect=["tcp/127.0.0.1:7447"]),
                TrainConfig(task="nav-1"), station_id="human-0", port=0)   # until SIGTERM
    # prints: teaching station human-0: http://127.0.0.1:41234/?token=Qm9...

The token comes from ``EARLY_TEACHING_TOKEN`` when set (the launcher sets it, so the
token never shows in a process list or ``services.json``), else a fresh random one. The
URL is printed in full only to a terminal; a log file gets it with the token masked.
Given a certificate and its key (``tls=(cert, key)``) the station serves HTTPS.
"""

from __future__ import annotations

import logging
import os
import re
import secrets
import socket
import sys
from pathlib import Path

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


def station_url(host: str, port: int, token: str, scheme: str = "http") -> str:
    """The address a person opens; a wildcard host is shown as this machine's name."""
    shown = socket.gethostname() if host in ("0.0.0.0", "::", "") else host
    if ":" in shown:  # an IPv6 literal
        shown = f"[{shown}]"
    return f"{scheme}://{shown}:{port}/?token={token}"


def masked(token: str) -> str:
    """``token`` as a log may show it: enough to tell two apart, too little to use.

    >>> masked("Qm9vZGxlLWRvb2RsZQ")
    'Qm9v...(18 chars)'
    """
    return f"{token[:4]}...({len(token)} chars)"


class MaskTokens(logging.Filter):
    """Masks every ``token=...`` in a record: uvicorn logs each websocket's URL."""

    _TOKEN = re.compile(r"token=([^\s&\"'#]+)")

    def filter(self, record: logging.LogRecord) -> bool:
        message = record.getMessage()
        if "token=" in message:
            record.msg = self._TOKEN.sub(lambda m: f"token={masked(m[1])}", message)
            record.args = ()
        return True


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
    tls: tuple[Path, Path] | None = None,
) -> None:
    """Serve the station's page and answer requests through it until SIGTERM or SIGINT.

    ``tls`` is a PEM certificate and its key: the page is then served over HTTPS.
    """
    token = station_token()
    for handler in logging.getLogger().handlers:
        handler.addFilter(MaskTokens())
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
                ssl_certfile=None if tls is None else str(tls[0]),
                ssl_keyfile=None if tls is None else str(tls[1]),
            )
        )
        scheme = "http" if tls is None else "https"
        port = int(sock.getsockname()[1])
        # A redirected stdout is a log file (logs/teach-0.log): the token stays out of it.
        shown = token if sys.stdout.isatty() else masked(token)
        url = station_url(host, port, shown, scheme)
        mode = "guided" if station.guided else "unguided: click a start, then drive"
        print(f"teaching station {station_id} ({mode}): {url}", flush=True)
        if not sys.stdout.isatty() and not os.environ.get(TOKEN_ENV, "").strip():
            print(f"(the token is masked here; set {TOKEN_ENV} to choose it)", flush=True)
        log.info("teaching station %s serving on port %d", station_id, sock.getsockname()[1])
        try:
            server.run(sockets=[sock])
        finally:
            runtime.stopping.set()
            sock.close()
