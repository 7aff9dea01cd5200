"""The embedded default: every service of a run as a local process on loopback zenoh.

``early train`` (without ``--inline``) calls :func:`run_embedded`, which opens
the hub session itself (a listening peer on a free loopback port: zenoh peers do
not route for one another, so every service is a client of this one), starts the
learner, the query broker, the demonstrators and ``actors`` actors, follows the
learner's status for the progress bar and stops everything at the end::

    summary = run_embedded(config, Path("runs/nav-1-early-0"), EmbeddedOptions(actors=2))

Each service's output goes to ``<run dir>/logs/<name>.log``; ``services.json``
lists each service's role, pid and metrics URL.

``demonstrator="human"`` starts a teaching station (``teach-0``, worker id ``human-0``)
instead of the RRT* workers and prints its URL; ``"mixed"`` starts both, people first,
the oracle answering what no person took within ``human_timeout`` seconds::

    run_embedded(config, run_dir, EmbeddedOptions(demonstrator="human", teach_port=8765))
"""

from __future__ import annotations

import json
import os
import re
import secrets
import signal
import subprocess
import sys
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import IO, TYPE_CHECKING, Any

from early.config import TrainConfig
from early.learner import Progress
from early.methods import validate
from early.run_dir import write_json_atomic
from early.torch_setup import THREADS_ENV
from services.bus import BusConfig, Keys, RejectCounter, free_port, open_session, subscribe
from services.messages import LearnerStatus
from services.service import LAUNCHER_PID_ENV, torch_threads

if TYPE_CHECKING:
    from services.ray_pool import RayPool


class LaunchError(RuntimeError):
    """A service of the embedded run failed before the run completed."""


@dataclass
class EmbeddedOptions:
    actors: int = 2
    oracle_workers: int = 1
    ray: bool = False  # actors and RRT* workers as Ray actors instead of local processes
    ray_address: str | None = None  # an existing Ray cluster; None starts a local Ray
    stop_timeout: float = 10.0  # seconds between SIGTERM and SIGKILL at shutdown
    learner_args: list[str] = field(default_factory=list)  # extra `early learner` options
    demonstrator: str = "rrt"  # rrt, human (a teaching station) or mixed (both)
    teach_port: int = 0  # the station's web port; 0 picks a free one
    teach_host: str = "127.0.0.1"
    teach_rate: float = 10.0  # env steps per second while a person drives
    human_timeout: float = 600.0  # seconds a person has per request (mixed: before the oracle)
    task_load_wait: float = 600.0  # seconds a finished run waits for an open session's form

    @property
    def people(self) -> bool:
        return self.demonstrator in ("human", "mixed")

    @property
    def planners(self) -> bool:
        return self.demonstrator in ("rrt", "mixed")


DEMONSTRATORS = ("rrt", "human", "mixed")


@dataclass
class ServiceProcess:
    name: str
    role: str
    command: list[str]
    metrics_port: int
    process: subprocess.Popen | None = None
    log: IO[bytes] | None = None

    @property
    def metrics_url(self) -> str:
        return f"http://127.0.0.1:{self.metrics_port}/metrics"


def run_name_for(run_dir: Path) -> str:
    """A zenoh-safe run name from the run directory's name."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", run_dir.resolve().name) or "run"


def _module_command(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def plan_services(
    config_path: Path, run_dir: Path, run: str, endpoint: str, options: EmbeddedOptions
) -> list[ServiceProcess]:
    """The local processes of a run, in start order (learner first: actors wait for it).

    Under Ray only the learner and the broker are local processes.
    """
    common = ["--run", run, "--config", str(config_path), "--connect", endpoint]
    services: list[ServiceProcess] = []

    def add(name: str, role: str, module: str, *args: str) -> None:
        port = free_port()
        command = _module_command(module, *common, "--metrics-port", str(port), *args)
        services.append(ServiceProcess(name, role, command, port))

    learner_args, broker_args = list(options.learner_args), []
    if options.people:
        learner_args += ["--task-load-wait", str(options.task_load_wait)]
        broker_args += ["--human-timeout", str(options.human_timeout)]
        if options.planners:
            broker_args += ["--fallback-after", str(options.human_timeout)]
    add("learner", "learner", "services.learner", "--run-dir", str(run_dir), *learner_args)
    add("broker", "broker", "services.query_broker", "--run-dir", str(run_dir), *broker_args)
    if options.people:  # a local process even under Ray: the person is at this machine
        add(
            "teach-0",
            "demonstrator",
            "services.oracle",
            *("--kind", "human", "--worker-id", "human-0"),
            *("--host", options.teach_host, "--port", str(options.teach_port)),
            *("--teach-rate", str(options.teach_rate)),
        )
    if options.ray:
        return services
    for i in range(options.oracle_workers if options.planners else 0):
        add(
            f"oracle-{i}",
            "demonstrator",
            "services.oracle",
            "--kind",
            "rrt",
            "--worker-id",
            f"rrt-{i}",
        )
    for i in range(options.actors):
        add(f"actor-{i}", "actor", "services.actor", "--actor-id", f"a{i}")
    return services


def start_ray_services(
    config: TrainConfig, run: str, endpoint: str, options: EmbeddedOptions
) -> RayPool:
    """Actors and RRT* workers as Ray actors that connect to this run's hub."""
    from services.ray_pool import RayPool
    from services.service import ServiceOptions

    pool = RayPool(options.ray_address)
    service_options = ServiceOptions(run=run, connect=[endpoint])
    for i in range(options.oracle_workers if options.planners else 0):
        pool.start("demonstrator", f"rrt-{i}", service_options, config)
    for i in range(options.actors):
        pool.start("actor", f"a{i}", service_options, config, seed=config.seed * 1000 + i)
    return pool


def write_services_json(
    run_dir: Path,
    endpoint: str,
    services: list[ServiceProcess],
    ray_services: list[dict[str, Any]] | None = None,
) -> None:
    """``services.json`` for people, ``prometheus_targets.json`` for Prometheus (file_sd)."""
    entries = [
        {
            "name": s.name,
            "role": s.role,
            "pid": None if s.process is None else s.process.pid,
            "metrics_url": s.metrics_url,
            "command": s.command,
        }
        for s in services
    ]
    for hosted in ray_services or []:
        role = "actor" if hosted["ident"].startswith("a") else "demonstrator"
        entries.append(
            {
                "name": hosted["ident"],
                "role": role,
                "pid": hosted["pid"],
                "metrics_url": hosted["metrics_url"],
                "ray": True,
            }
        )
    write_json_atomic(run_dir / "services.json", {"hub": endpoint, "services": entries})
    targets = [
        {
            "targets": [entry["metrics_url"].split("//", 1)[1].split("/", 1)[0]],
            "labels": {
                "role": entry["role"],
                "service": entry["name"],
                "run": run_name_for(run_dir),
            },
        }
        for entry in entries
    ]
    write_json_atomic(run_dir / "prometheus_targets.json", targets)
    # Prometheus globs only a path's last segment, so the run also registers itself in
    # one folder beside the run directories, which deploy/prometheus.yml watches.
    discovery = discovery_path(run_dir)
    discovery.parent.mkdir(exist_ok=True)
    write_json_atomic(discovery, targets)


def discovery_path(run_dir: Path) -> Path:
    """``<runs>/.prometheus/<run>.json``: this run's targets while it runs."""
    return run_dir.resolve().parent / ".prometheus" / f"{run_name_for(run_dir)}.json"


def stop_all(services: list[ServiceProcess], timeout: float) -> None:
    """SIGTERM every live service, then SIGKILL what is left after ``timeout`` seconds."""
    for service in services:
        if service.process is not None and service.process.poll() is None:
            service.process.send_signal(signal.SIGTERM)
    deadline = time.monotonic() + timeout
    for service in services:
        if service.process is None:
            continue
        try:
            service.process.wait(timeout=max(0.1, deadline - time.monotonic()))
        except subprocess.TimeoutExpired:
            service.process.kill()
            service.process.wait()
        if service.log is not None:
            service.log.close()


def run_embedded(
    config: TrainConfig,
    run_dir: Path,
    options: EmbeddedOptions | None = None,
    progress: Callable[[Progress], None] | None = None,
) -> dict[str, Any]:
    """Run one training job as local services; return the learner's summary."""
    options = options or EmbeddedOptions()
    validate(config)
    if options.actors < 1:
        raise ValueError(f"an embedded run needs at least one actor, got {options.actors}")
    if options.demonstrator not in DEMONSTRATORS:
        raise ValueError(f"demonstrator must be one of {', '.join(DEMONSTRATORS)}")
    if options.people and options.teach_port == 0:
        options.teach_port = free_port(options.teach_host)  # chosen here, to print the URL
    run_dir = Path(run_dir)
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "train_config.json"
    config_path.write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    run = run_name_for(run_dir)
    endpoint = f"tcp/127.0.0.1:{free_port()}"
    hub = open_session(BusConfig.hub(endpoint))
    done = threading.Event()

    def on_status(status: LearnerStatus) -> None:
        if progress is not None:
            progress(
                Progress(
                    status.env_step,
                    status.total_steps,
                    None if status.success_rate < 0 else status.success_rate,
                    status.demos_used,
                    status.demo_budget,
                    status.steps_per_second,
                )
            )
        if status.done:
            done.set()

    subscriber = subscribe(
        hub, Keys(run).status, LearnerStatus, on_status, RejectCounter("launcher")
    )
    services = plan_services(config_path, run_dir, run, endpoint, options)
    # The services stop by themselves if this process dies without stopping them.
    env = {**os.environ, "PYTHONUNBUFFERED": "1", LAUNCHER_PID_ENV: str(os.getpid())}
    if options.people:
        # To the station by its environment, never its command line (visible to every user).
        env.setdefault("EARLY_TEACHING_TOKEN", secrets.token_urlsafe(32))
        from services.teaching.server import station_url

        url = station_url(options.teach_host, options.teach_port, env["EARLY_TEACHING_TOKEN"])
        print(f"teaching station: open {url}", file=sys.stderr, flush=True)
    pool: RayPool | None = None
    try:
        for service in services:
            service.log = (run_dir / "logs" / f"{service.name}.log").open("wb")
            service.process = subprocess.Popen(
                service.command,
                stdout=service.log,
                stderr=subprocess.STDOUT,
                env={**env, THREADS_ENV: str(torch_threads(service.role))},
            )
        write_services_json(run_dir, endpoint, services)
        if options.ray:
            # Ray takes a while to start its workers; the local services are listed already.
            pool = start_ray_services(config, run, endpoint, options)
            write_services_json(run_dir, endpoint, services, pool.describe())
        learner = services[0].process
        assert learner is not None
        while not done.wait(0.25):
            code = learner.poll()
            if code is not None:
                if (run_dir / "summary.json").is_file() and code == 0:
                    break
                raise LaunchError(
                    f"the learner exited with code {code} before the run completed; "
                    f"see {run_dir / 'logs' / 'learner.log'}"
                )
        learner.wait(timeout=60)
    finally:
        stop_all(services, options.stop_timeout)
        if pool is not None:
            pool.shutdown()
        discovery_path(run_dir).unlink(missing_ok=True)
        subscriber.undeclare()
        hub.close()
    return json.loads((run_dir / "summary.json").read_text())
