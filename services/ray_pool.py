"""Actors and RRT* workers as Ray actors, restarted by Ray when they die.

The launcher uses this with ``early train --ray`` (a local Ray instance) or
``--ray-address HOST:PORT`` (an existing cluster, see deploy/ray-cluster.yaml)::

    pool = RayPool(address=None)
    pool.start("actor", "a0", options, config, seed=7)
    pool.start("demonstrator", "rrt-0", options, config)
    ...
    pool.shutdown()

Each Ray actor runs its service on a thread started in its constructor, so when
Ray restarts a dead actor (``max_restarts=-1``) the service comes back by
itself, under the same id, and rejoins the bus. A service thread that ends while
its actor lives (it raised) is no such death, so :meth:`RayPool.check` kills that
actor for Ray to restart, and reports every actor whose process changed, with its
new metrics URL, for the launcher to list::

    restarted = pool.check()    # ["a1"]: its thread had stopped, or Ray restarted it
    pool.described()            # each actor's id, pid, metrics URL and restarts
"""

from __future__ import annotations

import dataclasses
import os
import threading
from collections.abc import Callable
from typing import Any

import ray

from early.config import TrainConfig
from early.torch_setup import THREADS_ENV, torch_threads
from services.bus import ANY_ADDRESS, free_port
from services.service import ServiceOptions, setup_logging


def service_target(
    role: str, ident: str, options: ServiceOptions, config: TrainConfig, extra: dict[str, Any]
) -> Callable[[], None]:
    """What a :class:`ServiceHost` runs: the service of ``role`` under the id ``ident``."""
    if role == "actor":
        from services.actor.service import run_actor

        return lambda: run_actor(options, config, actor_id=ident, **extra)
    if role == "demonstrator":
        from services.oracle.rrt_worker import run_rrt_worker

        return lambda: run_rrt_worker(options, config, worker_id=ident, **extra)
    raise ValueError(f"Ray hosts actors and demonstrators, not {role!r}")


@ray.remote(max_restarts=-1, max_task_retries=-1, num_cpus=0.5, max_concurrency=4)
class ServiceHost:
    """One service process under Ray: an actor (role ``actor``) or an RRT* worker.

    Its /metrics page is on ``options["metrics_host"]``, or on its node's address when
    that is empty.
    """

    def __init__(
        self,
        role: str,
        ident: str,
        options: dict[str, Any],
        config: dict[str, Any],
        extra: dict[str, Any],
    ):
        setup_logging()
        os.environ.setdefault(THREADS_ENV, "1")
        # Empty: this node's address in the cluster, where a Prometheus that reaches it looks.
        bind = options["metrics_host"] or ray.util.get_node_ip_address()
        self.host = ray.util.get_node_ip_address() if bind in ANY_ADDRESS else bind
        self.port = free_port(bind)
        service_options = ServiceOptions(
            **{**options, "metrics_port": self.port, "metrics_host": bind}
        )
        target = service_target(role, ident, service_options, TrainConfig.from_dict(config), extra)
        self.thread = threading.Thread(target=target, daemon=True)
        self.thread.start()

    def pid(self) -> int:
        return os.getpid()

    def metrics_url(self) -> str:
        return f"http://{self.host}:{self.port}/metrics"

    def running(self) -> bool:
        return self.thread.is_alive()


class RayPool:
    """The Ray actors of one run, on a local Ray (``address=None``) or the cluster at
    ``address``; :attr:`node_ip` is this machine's address on the cluster's network."""

    def __init__(self, address: str | None = None):
        if not ray.is_initialized():
            ray.init(
                address=address,
                include_dashboard=False,
                log_to_driver=False,
                configure_logging=False,
                # The local actors' rule: one thread, or the value the user exported.
                runtime_env={"env_vars": {THREADS_ENV: str(torch_threads("actor"))}},
            )
        self.handles: dict[str, Any] = {}
        self.roles: dict[str, str] = {}  # each Ray actor's role, by its id
        self._described: dict[str, dict[str, Any]] = {}  # the last look at each actor
        self.restarts: dict[str, int] = {}

    @property
    def node_ip(self) -> str:
        return ray.util.get_node_ip_address()

    def start(
        self, role: str, ident: str, options: ServiceOptions, config: TrainConfig, **extra: Any
    ) -> Any:
        handle = ServiceHost.options(name=None).remote(
            role, ident, dataclasses.asdict(options), config.to_dict(), extra
        )
        self.handles[ident] = handle
        self.roles[ident] = role
        self.restarts[ident] = 0
        return handle

    def describe(self, timeout: float = 180.0) -> list[dict[str, Any]]:
        """Each Ray actor's role, id, pid and metrics URL (waits until they are constructed)."""
        idents = list(self.handles)
        pids = ray.get([self.handles[i].pid.remote() for i in idents], timeout=timeout)
        urls = ray.get([self.handles[i].metrics_url.remote() for i in idents], timeout=timeout)
        for i, p, u in zip(idents, pids, urls, strict=True):
            self._described[i] = {"role": self.roles[i], "ident": i, "pid": p, "metrics_url": u}
        return self.described()

    def described(self) -> list[dict[str, Any]]:
        return [entry | {"restarts": self.restarts[i]} for i, entry in self._described.items()]

    def check(self, timeout: float = 2.0) -> list[str]:
        """The actors started again since the last look: by Ray (their process died) or
        here (their service thread had ended). An actor that does not answer within
        ``timeout`` (Ray is restarting it) is looked at next time."""
        changed: list[str] = []
        for ident, handle in self.handles.items():
            try:
                running, pid, url = ray.get(
                    [handle.running.remote(), handle.pid.remote(), handle.metrics_url.remote()],
                    timeout=timeout,
                )
            except Exception:  # dead, restarting or slow: Ray's business until it answers
                continue
            known = self._described.get(ident)
            if known is not None and known["pid"] != pid:
                self.restarts[ident] += 1
                changed.append(ident)
            self._described[ident] = {
                "role": self.roles[ident],
                "ident": ident,
                "pid": pid,
                "metrics_url": url,
            }
            if not running:
                # Its service raised while the actor lives: Ray restarts a killed actor.
                ray.kill(handle, no_restart=False)
        return changed

    def shutdown(self) -> None:
        for handle in self.handles.values():
            ray.kill(handle, no_restart=True)
        self.handles.clear()
        self.roles.clear()
        ray.shutdown()
