"""What every service process shares: options, its bus session, metrics and a clean stop.

A service is thin: it wires one piece of :mod:`early` to the bus. This module
gives each one the same start and stop::

    with ServiceRuntime(options, role="learner", ident="0") as runtime:
        runtime.subscribe(runtime.keys.transitions, TransitionBatch, on_batch)
        weights_out = runtime.publisher(runtime.keys.weights, reliable=True)
        while not runtime.stopping.wait(0.05):
            ...  # the service's own loop

Every publisher, subscriber and acked sender of a service comes from its runtime, which
gives each the run's seal (:attr:`ServiceOptions.seal`): with a run key, everything
the service sends is sealed and everything it takes is checked; without, nothing is.

``SIGTERM`` and ``SIGINT`` set :attr:`ServiceRuntime.stopping`; leaving the
``with`` block closes the session (which withdraws the liveliness token) and
stops the metrics server. A service that an embedded run's launcher started
(``$EARLY_LAUNCHER_PID``) also stops once that launcher is gone, however it went
(SIGKILL, the OOM killer), instead of running on with nobody to stop it.
"""

from __future__ import annotations

import logging
import os
import signal
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from types import FrameType, TracebackType
from typing import Any, TypeVar

import zenoh
from prometheus_client import CollectorRegistry, ProcessCollector, start_http_server

from services.bus import (
    BusConfig,
    Keys,
    Publisher,
    RejectCounter,
    ReliableSender,
    declare_alive,
    open_session,
    publisher,
    subscribe,
)
from services.messages import Message
from services.seal import Seal, run_key_from_environment

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

# Set by the embedded launcher for the services it starts: its pid.
LAUNCHER_PID_ENV = "EARLY_LAUNCHER_PID"
LAUNCHER_CHECK_EVERY = 1.0  # seconds between two looks at whether the launcher is alive


@dataclass
class ServiceOptions:
    """The options every ``early <service>`` command takes.

    ``connect`` lists the endpoints of the hub (embedded runs) or the site's zenoh
    router (many machines); ``mode`` is ``client`` for both, ``peer`` for a service
    that also listens. ``zenoh_config`` is a zenoh JSON5 file under these settings
    (TLS, timeouts). ``metrics_port`` 0 picks a free port.
    """

    run: str
    connect: list[str] = field(default_factory=list)
    listen: list[str] = field(default_factory=list)
    mode: str = "client"
    metrics_port: int = 0
    metrics_host: str = "127.0.0.1"
    connect_timeout: float = 20.0  # seconds to keep trying to reach the hub or router
    zenoh_config: Path | None = None
    extra: dict[str, Any] = field(default_factory=dict)
    # From the environment, never the command line (visible to every user).
    run_key: str | None = field(default_factory=run_key_from_environment, repr=False)

    @property
    def seal(self) -> Seal | None:
        """What seals every message of the run (None: no run key, nothing is sealed)."""
        return None if self.run_key is None else Seal(self.run_key.encode())

    @classmethod
    def from_cli(
        cls,
        run: str,
        connect: list[str],
        listen: list[str],
        zenoh_config: Path | None,
        metrics_host: str,
        metrics_port: int,
        connect_timeout: float,
    ) -> ServiceOptions:
        """The options of an ``early <service>`` command, the same way for every service.

        A service that listens is a peer (others may connect to it); one that only
        connects is a client of the hub or router.
        """
        return cls(
            run=run,
            connect=list(connect),
            listen=list(listen),
            mode="peer" if listen else "client",
            metrics_port=metrics_port,
            metrics_host=metrics_host,
            connect_timeout=connect_timeout,
            zenoh_config=zenoh_config,
        )

    def bus_config(self) -> BusConfig:
        return BusConfig(
            mode=self.mode,  # type: ignore[arg-type]
            listen=list(self.listen),
            connect=list(self.connect),
            extra=dict(self.extra),
            file=self.zenoh_config,
        )


class HubUnreachable(ConnectionError):
    """No hub or zenoh router answered at the endpoints a service was given."""


def open_session_retrying(config: BusConfig, timeout: float) -> zenoh.Session:
    """Open a session, retrying while the hub or router is not up yet.

    A zenoh client fails at once when nothing listens; services started side by
    side must not depend on which process wins the race. After ``timeout``
    seconds it raises :class:`HubUnreachable`, which names the endpoints.
    """
    deadline = time.monotonic() + timeout
    warned = False
    while True:
        try:
            return open_session(config)
        except zenoh.ZError as err:
            where = ", ".join(config.connect or config.file_endpoints("connect")) or "the bus"
            if time.monotonic() > deadline:
                raise HubUnreachable(
                    f"nothing answers at {where} (tried for {timeout:g} s): start the hub "
                    "or zenoh router there first, or point --connect at it"
                ) from err
            if not warned:  # said at once, so a wrong address is not a silent wait
                log.warning("nothing answers at %s yet; trying for up to %g s", where, timeout)
                warned = True
            time.sleep(0.2)


class ServiceRuntime:
    """A service's session, keys, metrics registry and HTTP server, and its stop flag."""

    def __init__(self, options: ServiceOptions, role: str, ident: str):
        self.options = options
        self.role = role
        self.ident = ident
        self.keys = Keys(options.run)
        self.registry = CollectorRegistry()
        self.rejected = RejectCounter(role, registry=self.registry)
        # CPU seconds, resident memory and open fds of this process, for every service.
        ProcessCollector(registry=self.registry)
        self.stopping = threading.Event()
        self.seal = options.seal
        self.session: zenoh.Session | None = None
        self.metrics_port: int | None = None
        self._token: object | None = None
        self._http: object | None = None

    @property
    def metrics_url(self) -> str:
        return f"http://{self.options.metrics_host}:{self.metrics_port}/metrics"

    # ----------------------------------------------------------------- the bus, sealed

    def _open(self) -> zenoh.Session:
        if self.session is None:
            raise RuntimeError("the runtime's session opens when its with block is entered")
        return self.session

    def publisher(self, key: str, reliable: bool) -> Publisher:
        """A publisher on ``key`` (see :func:`services.bus.publisher`) with the run's seal."""
        return publisher(self._open(), key, reliable, seal=self.seal)

    def subscribe(
        self, key: str, message_type: type[M], on_message: Callable[[M], None]
    ) -> zenoh.Subscriber:
        """A subscriber (see :func:`services.bus.subscribe`) with the run's seal, counting
        what it drops in :attr:`rejected`."""
        return subscribe(self._open(), key, message_type, on_message, self.rejected, seal=self.seal)

    def reliable_sender(
        self, key: str, ack_key: str, ack_timeout: float = 2.0, attempts: int | None = 5
    ) -> ReliableSender:
        """A :class:`~services.bus.ReliableSender` with the run's seal, on copies and acks."""
        return ReliableSender(
            self._open(), key, ack_key, self.rejected, ack_timeout, attempts, seal=self.seal
        )

    def __enter__(self) -> ServiceRuntime:
        server, _thread = start_http_server(
            self.options.metrics_port, addr=self.options.metrics_host, registry=self.registry
        )
        self._http = server
        self.metrics_port = int(server.server_address[1])
        try:
            self.session = open_session_retrying(
                self.options.bus_config(), self.options.connect_timeout
            )
        except BaseException:
            # __exit__ does not run when __enter__ raises: free the port here.
            self._stop_http()
            raise
        self._token = declare_alive(self.session, self.keys, self.role, self.ident)
        if threading.current_thread() is threading.main_thread():
            signal.signal(signal.SIGTERM, self._on_signal)
            signal.signal(signal.SIGINT, self._on_signal)
        launcher = os.environ.get(LAUNCHER_PID_ENV)
        if launcher:
            watch = threading.Thread(
                target=self._watch_launcher, args=(int(launcher),), daemon=True
            )
            watch.start()
        log.info("%s %s up; metrics at %s", self.role, self.ident, self.metrics_url)
        return self

    def _watch_launcher(self, launcher: int) -> None:
        """Stop once the process that started this one is no longer its parent.

        An orphan is adopted by another process, so its parent pid changes. Once a
        second is often enough to notice, and too rare to cost the main loop anything.
        """
        while not self.stopping.wait(LAUNCHER_CHECK_EVERY):
            if os.getppid() != launcher:
                log.warning("%s %s: launcher %d is gone, stopping", self.role, self.ident, launcher)
                self.stopping.set()

    def _on_signal(self, signum: int, frame: FrameType | None) -> None:
        log.info("%s %s: signal %d, stopping", self.role, self.ident, signum)
        self.stopping.set()

    def __exit__(
        self,
        exc_type: type[BaseException] | None,
        exc: BaseException | None,
        tb: TracebackType | None,
    ) -> None:
        self.stopping.set()
        self._token = None
        if self.session is not None:
            self.session.close()
        self._stop_http()

    def _stop_http(self) -> None:
        if self._http is not None:
            self._http.shutdown()  # type: ignore[attr-defined]
            self._http.server_close()  # type: ignore[attr-defined]
            self._http = None


def setup_logging(level: str = "INFO", log_file: Path | None = None) -> None:
    """One log format for every service: time, role, message; to stderr and a file."""
    handlers: list[logging.Handler] = [logging.StreamHandler()]
    if log_file is not None:
        log_file.parent.mkdir(parents=True, exist_ok=True)
        handlers.append(logging.FileHandler(log_file))
    logging.basicConfig(
        level=level,
        format="%(asctime)s %(levelname)s %(name)s: %(message)s",
        handlers=handlers,
        force=True,
    )
