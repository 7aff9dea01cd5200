"""The embedded default: every service of a run as a local process on loopback zenoh.

``early train`` (without ``--inline``) calls :func:`run_embedded`, which opens
the hub session itself (a listening peer on a free loopback port: zenoh peers do
not route for one another, so every service is a client of this one), starts the
learner, the query broker, the demonstrators and ``actors`` actors, follows the
learner's status for the progress bar and stops everything at the end::

    summary = run_embedded(config, Path("runs/nav-1-early-0"), EmbeddedOptions(actors=2))

Each service's output goes to ``<run dir>/logs/<name>.log``; ``services.json``
lists each service's role, pid and metrics URL. On an existing Ray cluster
(``ray_address``) the hub listens on this node's address in the cluster instead, and
the Ray-hosted actors and RRT* workers dial it there (:meth:`EmbeddedOptions.bus`).

``demonstrator="human"`` starts a teaching station (``teach-0``, worker id ``human-0``)
instead of the RRT* workers and prints its URL; ``"mixed"`` starts both, people first,
the oracle answering what no person took within ``human_timeout`` seconds::

    run_embedded(config, run_dir, EmbeddedOptions(demonstrator="human", teach_port=8765))
"""

from __future__ import annotations

import json
import os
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

from prometheus_client import CollectorRegistry, Counter, start_http_server

from early.config import TrainConfig
from early.learner import Progress
from early.methods import validate
from early.run_dir import write_json_atomic
from early.torch_setup import THREADS_ENV, torch_threads
from services.actor.episodes import actor_id, actor_seed
from services.bus import (
    ANY_ADDRESS,
    BusConfig,
    Keys,
    RejectCounter,
    free_port,
    open_session,
    run_name_for,
    subscribe,
    watch_alive,
)
from services.learner.demonstrators import absence_note
from services.messages import LearnerStatus
from services.seal import RUN_KEY_ENV, RUN_KEY_FILE, Seal
from services.service import LAUNCHER_PID_ENV
from services.supervision import CrashLoop, Liveliness, RestartPolicy

if TYPE_CHECKING:
    from services.ray_pool import RayPool


RAY_CHECK_EVERY = 2.0  # seconds between two looks at the Ray actors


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
    listen: list[str] = field(default_factory=list)  # the hub's endpoints; none: loopback
    connect: list[str] = field(default_factory=list)  # a router the hub (or every service) joins
    zenoh_config: str | None = None  # a zenoh JSON5 file for the hub and every service
    metrics_host: str = "127.0.0.1"  # where every service serves /metrics
    teach_rate: float = 10.0  # env steps per second while a person drives
    human_timeout: float = 600.0  # seconds a person has per request (mixed: before the oracle)
    task_load_wait: float = 600.0  # seconds a finished run waits for an open session's form
    resume: bool = False  # go on with the run in the directory (the learner from its checkpoint)
    # When a service that exited is started again, and when a crash loop stops the run.
    policy: RestartPolicy = field(default_factory=RestartPolicy)

    def bus(self, node_ip: str | None = None) -> HubPlan:
        """The launcher's own session, and the endpoints the services connect to.

        With ``listen`` the launcher is the hub there (and joins ``connect``, if any);
        with ``connect`` alone it and every service are clients of that router; with
        neither it is a hub on a free loopback port, or on a free port of ``node_ip``,
        this machine's address in an existing Ray cluster (``ray_address``), whose
        workers on other nodes must reach it.
        """
        file = self.zenoh_file("observer")
        if self.connect and not self.listen:
            hub = BusConfig(mode="client", connect=list(self.connect), file=file)
            return HubPlan(hub, list(self.connect), list(self.connect))
        host = node_ip or "127.0.0.1"
        listen = list(self.listen) or [f"tcp/{host}:{free_port(host)}"]
        hub = BusConfig(mode="peer", listen=listen, connect=list(self.connect), file=file)
        local = [reachable_here(endpoint) for endpoint in listen]
        hosted = local if node_ip is None else [reachable_at(e, node_ip) for e in listen]
        return HubPlan(hub, local, hosted)

    def zenoh_file(self, role: str) -> Path | None:
        """The zenoh file of a service of ``role`` (``observer``: the launcher's session).

        ``zenoh_config`` is one file for all, or a directory of ``<role>.json5`` files,
        so that each service proves its own role under the router's access control.
        """
        if self.zenoh_config is None:
            return None
        path = Path(self.zenoh_config)
        return path / f"{role}.json5" if path.is_dir() else path

    def hosted_metrics_host(self) -> str:
        """Where a Ray-hosted service serves /metrics: ``metrics_host`` on a local Ray; on an
        existing cluster any address if that is one, else its own node's address ("")."""
        if self.ray_address is None or self.metrics_host in ANY_ADDRESS:
            return self.metrics_host
        return ""

    @property
    def people(self) -> bool:
        return self.demonstrator in ("human", "mixed")

    @property
    def planners(self) -> bool:
        return self.demonstrator in ("rrt", "mixed")


DEMONSTRATORS = ("rrt", "human", "mixed")


@dataclass(frozen=True)
class HubPlan:
    """Where a run's bus is: the launcher's session and what each kind of service dials."""

    launcher: BusConfig
    local: list[str]  # the endpoints of the services this launcher starts
    hosted: list[str]  # the endpoints of the Ray workers, on this node or others


def reachable_here(endpoint: str) -> str:
    """``endpoint`` as a process on this machine connects to it: any address is loopback.

    >>> reachable_here("tcp/0.0.0.0:7447")
    'tcp/127.0.0.1:7447'
    """
    return reachable_at(endpoint, "127.0.0.1")


def reachable_at(endpoint: str, host: str) -> str:
    """``endpoint`` as another machine connects to it, ``host`` being this one's address.

    >>> reachable_at("tls/0.0.0.0:7448", "198.18.0.1")
    'tls/198.18.0.1:7448'
    >>> reachable_at("tcp/[::]:7447", "10.0.0.1")
    'tcp/10.0.0.1:7447'
    >>> reachable_at("tcp/198.18.0.1:7447", "10.0.0.1")
    'tcp/198.18.0.1:7447'
    """
    proto, sep, address = endpoint.partition("/")
    bound, colon, rest = address.rpartition(":")
    if sep and colon and bound.strip("[]") in ANY_ADDRESS:
        return f"{proto}/{host}:{rest}"
    return endpoint


@dataclass
class ServiceProcess:
    name: str
    role: str
    command: list[str]
    metrics_port: int
    token: tuple[str, str] = ("", "")  # the (role, id) of its liveliness token
    process: subprocess.Popen | None = None
    log: IO[bytes] | None = None
    restarts: int = 0
    metrics_host: str = "127.0.0.1"

    @property
    def metrics_url(self) -> str:
        return f"http://{self.metrics_host}:{self.metrics_port}/metrics"


def _module_command(module: str, *args: str) -> list[str]:
    return [sys.executable, "-m", module, *args]


def plan_services(
    config_path: Path, run_dir: Path, run: str, endpoints: list[str], options: EmbeddedOptions
) -> list[ServiceProcess]:
    """The local processes of a run, in start order (learner first: actors wait for it).

    Under Ray only the learner and the broker are local processes.
    """
    common = ["--run", run, "--config", str(config_path)]
    for endpoint in endpoints:
        common += ["--connect", endpoint]
    common += ["--metrics-host", options.metrics_host]
    services: list[ServiceProcess] = []

    def add(
        name: str, role: str, module: str, *args: str, token: tuple[str, str], zenoh_role: str = ""
    ) -> None:
        port = free_port(options.metrics_host)
        zenoh_file = options.zenoh_file(zenoh_role or role)
        if zenoh_file is not None:
            args = ("--zenoh-config", str(zenoh_file), *args)
        command = _module_command(module, *common, "--metrics-port", str(port), *args)
        services.append(
            ServiceProcess(name, role, command, port, token, metrics_host=options.metrics_host)
        )

    learner_args, broker_args = list(options.learner_args), []
    if options.resume:
        learner_args.append("--resume")
    if options.people:
        learner_args += ["--task-load-wait", str(options.task_load_wait)]
        broker_args += ["--human-timeout", str(options.human_timeout)]
        if options.planners:
            broker_args += ["--fallback-after", str(options.human_timeout)]
    learner_token, broker_token = ("learner", "0"), ("broker", "0")
    add(
        "learner",
        "learner",
        "services.learner",
        "--run-dir",
        str(run_dir),
        *learner_args,
        token=learner_token,
    )
    add(
        "broker",
        "broker",
        "services.query_broker",
        "--run-dir",
        str(run_dir),
        *broker_args,
        token=broker_token,
    )
    if options.people:  # a local process even under Ray: the person is at this machine
        add(
            "teach-0",
            "demonstrator",
            "services.oracle",
            *("--kind", "human", "--worker-id", "human-0"),
            *("--host", options.teach_host, "--port", str(options.teach_port)),
            *("--teach-rate", str(options.teach_rate)),
            token=("teaching", "human-0"),
            zenoh_role="station",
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
            token=("oracle", f"rrt-{i}"),
        )
    for i in range(options.actors):
        # No --seed: the actor takes actor_seed(run seed, its id), as a Ray actor is given.
        ident = actor_id(i)
        add(f"actor-{i}", "actor", "services.actor", "--actor-id", ident, token=("actor", ident))
    return services


@dataclass(frozen=True)
class HostedService:
    """A service the launcher hands to Ray: its role, its id and its extra arguments."""

    role: str
    ident: str
    extra: dict[str, Any] = field(default_factory=dict)


def plan_ray_services(config: TrainConfig, options: EmbeddedOptions) -> list[HostedService]:
    """The services of a run that Ray hosts (RRT* workers, then actors), in start order."""
    planned = [
        HostedService("demonstrator", f"rrt-{i}")
        for i in range(options.oracle_workers if options.planners else 0)
    ]
    for i in range(options.actors):
        ident = actor_id(i)
        planned.append(HostedService("actor", ident, {"seed": actor_seed(config.seed, ident)}))
    return planned


def start_ray_services(
    pool: RayPool,
    config: TrainConfig,
    run: str,
    endpoints: list[str],
    options: EmbeddedOptions,
    run_key: str,
) -> None:
    """Actors and RRT* workers as Ray actors that connect to ``endpoints``, the run's bus
    as Ray's workers reach it (:attr:`HubPlan.hosted`)."""
    from services.service import ServiceOptions

    for hosted in plan_ray_services(config, options):
        service_options = ServiceOptions(
            run=run,
            connect=list(endpoints),
            zenoh_config=options.zenoh_file(hosted.role),
            metrics_host=options.hosted_metrics_host(),
            run_key=run_key,
        )
        pool.start(hosted.role, hosted.ident, service_options, config, **hosted.extra)


def write_services_json(
    run_dir: Path,
    endpoint: str,
    services: list[ServiceProcess],
    ray_services: list[dict[str, Any]] | None = None,
    launcher_metrics_url: str | None = None,
) -> None:
    """``services.json`` for people, ``prometheus_targets.json`` for Prometheus (file_sd).

    Written again whenever a service is started again (a new pid, one more restart).
    """
    entries = [
        {
            "name": s.name,
            "role": s.role,
            "pid": None if s.process is None else s.process.pid,
            "metrics_url": s.metrics_url,
            "command": s.command,
            "restarts": s.restarts,
        }
        for s in services
    ]

    for hosted in ray_services or []:
        entries.append(
            {
                "name": hosted["ident"],
                "role": hosted["role"],
                "pid": hosted["pid"],
                "metrics_url": hosted["metrics_url"],
                "ray": True,
                "restarts": hosted.get("restarts", 0),
            }
        )
    listing: dict[str, Any] = {"hub": endpoint, "services": entries}
    scraped = list(entries)
    if launcher_metrics_url is not None:  # the launcher counts the restarts
        launcher = {"name": "launcher", "role": "launcher", "pid": os.getpid()}
        listing["launcher"] = launcher | {"metrics_url": launcher_metrics_url}
        scraped.append(listing["launcher"])
    write_json_atomic(run_dir / "services.json", listing)
    targets = [
        {
            "targets": [entry["metrics_url"].split("//", 1)[1].split("/", 1)[0]],
            "labels": {
                "role": entry["role"],
                "service": entry["name"],
                "run": run_name_for(run_dir),
            },
        }
        for entry in scraped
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


def wait_for_previous_services(run_dir: Path, timeout: float = 30.0) -> None:
    """Wait until the services an earlier launch of this run started have exited.

    Left without their launcher they stop by themselves within seconds (the learner
    after its last checkpoint and summary); a resume must not run beside them.
    """
    path = run_dir / "services.json"
    if not path.is_file():
        return
    pids = [s["pid"] for s in json.loads(path.read_text())["services"] if s.get("pid")]
    deadline = time.monotonic() + timeout
    while (alive := [pid for pid in pids if _runs(pid, run_dir)]) and time.monotonic() < deadline:
        time.sleep(0.2)
    if alive:
        raise LaunchError(f"services of the earlier launch still run (pids {alive}); stop them")


def _runs(pid: int, run_dir: Path) -> bool:
    """Whether ``pid`` is still a service of this run (not a reused pid)."""
    try:
        command = Path(f"/proc/{pid}/cmdline").read_bytes().split(b"\0")
    except OSError:
        return False
    return run_name_for(run_dir).encode() in command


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
    if options.resume:
        wait_for_previous_services(run_dir)
    (run_dir / "logs").mkdir(parents=True, exist_ok=True)
    config_path = run_dir / "train_config.json"
    config_path.write_text(json.dumps(config.to_dict(), indent=2) + "\n")
    run = run_name_for(run_dir)
    pool: RayPool | None = None
    if options.ray:
        from services.ray_pool import RayPool

        # Joined first: on an existing cluster the hub listens where its nodes reach it.
        pool = RayPool(options.ray_address)
    plan = options.bus(pool.node_ip if pool is not None and options.ray_address else None)
    endpoints = plan.local
    endpoint = ",".join(endpoints)
    try:
        hub = open_session(plan.launcher)
    except BaseException:
        if pool is not None:
            pool.shutdown()
        raise
    done = threading.Event()
    # Only the services started here hold it: a status they did not seal is not the learner's.
    run_key = secrets.token_urlsafe(32)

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
                    note=absence_note(
                        status.no_demonstrator, status.demos_used, status.demo_budget
                    ),
                )
            )
        if status.done:
            done.set()

    subscriber = subscribe(
        hub,
        Keys(run).status,
        LearnerStatus,
        on_status,
        RejectCounter("launcher"),
        seal=Seal(run_key.encode()),
    )
    services = plan_services(config_path, run_dir, run, endpoints, options)
    # The services stop by themselves if this process dies without stopping them.
    env = {**os.environ, "PYTHONUNBUFFERED": "1", LAUNCHER_PID_ENV: str(os.getpid())}
    env[RUN_KEY_ENV] = run_key
    if options.people:
        announce_station(options, run_dir, env)
    registry = CollectorRegistry()
    restarts_total = Counter(
        "early_service_restarts",
        "Services of the run started again after they exited",
        ["role"],
        registry=registry,
    )
    metrics_port = free_port(options.metrics_host)
    http, _ = start_http_server(metrics_port, addr=options.metrics_host, registry=registry)
    metrics_url = f"http://{options.metrics_host}:{metrics_port}/metrics"
    ray_services: list[dict[str, Any]] | None = None

    def start(service: ServiceProcess) -> None:
        if service.log is not None:
            service.log.close()
        # A resumed run's logs, and a restarted service's, go on after what came before.
        mode = "ab" if options.resume or service.process is not None else "wb"
        service.log = (run_dir / "logs" / f"{service.name}.log").open(mode)
        service.process = subprocess.Popen(
            service.command,
            stdout=service.log,
            stderr=subprocess.STDOUT,
            # Fixed, the learner's too: on a shared host a learner timing its own updates
            # does not see what its second thread takes from the actors.
            env={**env, THREADS_ENV: str(torch_threads(service.role))},
        )

    def listed() -> None:
        write_services_json(run_dir, endpoint, services, ray_services, metrics_url)

    try:
        write_private(run_dir / RUN_KEY_FILE, run_key + "\n")
        for service in services:
            start(service)
        listed()
        if pool is not None:
            # Ray takes a while to start its workers; the local services are listed already.
            start_ray_services(pool, config, run, plan.hosted, options, run_key)
            ray_services = pool.describe()
            listed()

        def check_ray() -> None:
            nonlocal ray_services
            assert pool is not None
            restarted = pool.check()
            for ident in restarted:
                restarts_total.labels(role=pool.roles[ident]).inc()
                print(f"{ident} was started again under Ray", file=sys.stderr, flush=True)
            if restarted:
                ray_services = pool.described()
                listed()  # a restarted Ray actor's new metrics port

        supervise(
            services,
            run_dir,
            done,
            start,
            listed,
            restarts_total,
            options.policy,
            watch=lambda on_change: watch_alive(hub, Keys(run), on_change),
            check_pool=check_ray if pool is not None else None,
        )
        learner = services[0].process
        assert learner is not None
        learner.wait(timeout=60)
    finally:
        stop_all(services, options.stop_timeout)
        http.shutdown()
        if pool is not None:
            pool.shutdown()
        discovery_path(run_dir).unlink(missing_ok=True)
        (run_dir / RUN_KEY_FILE).unlink(missing_ok=True)
        subscriber.undeclare()
        hub.close()
    summary = json.loads((run_dir / "summary.json").read_text())
    summary["restarts"] = {service.name: service.restarts for service in services}
    if pool is not None:
        summary["restarts"] |= pool.restarts
    write_json_atomic(run_dir / "summary.json", summary)
    return summary


def write_private(path: Path, text: str) -> None:
    """Write ``text`` to ``path`` readable by the run's owner only, from the first byte."""
    path.touch(mode=0o600)
    path.chmod(0o600)
    path.write_text(text)


def announce_station(options: EmbeddedOptions, run_dir: Path, env: dict[str, str]) -> None:
    """Give the teaching station its token and tell the run's owner where it is."""
    # To the station by its environment, never its command line (visible to every user).
    env.setdefault("EARLY_TEACHING_TOKEN", secrets.token_urlsafe(32))
    from services.teaching.server import masked, station_url

    token = env["EARLY_TEACHING_TOKEN"]
    url = station_url(options.teach_host, options.teach_port, token)
    url_file = run_dir / "teaching_url"
    write_private(url_file, url + "\n")  # the token is a password
    if sys.stderr.isatty():
        print(f"teaching station: open {url}", file=sys.stderr, flush=True)
    else:  # a log file: the token stays out of it
        shown = station_url(options.teach_host, options.teach_port, masked(token))
        print(f"teaching station: {shown}; its URL is in {url_file}", file=sys.stderr)


def supervise(
    services: list[ServiceProcess],
    run_dir: Path,
    done: threading.Event,
    start: Callable[[ServiceProcess], None],
    listed: Callable[[], None],
    restarts_total: Counter,
    policy: RestartPolicy,
    watch: Callable[[Callable[[str, str, bool], None]], Any] | None = None,
    liveliness: Liveliness | None = None,
    check_pool: Callable[[], None] | None = None,
) -> None:
    """Start again every service that exits before the run is complete, until it is.

    The learner comes back from its checkpoint (``--resume``) and the actors with it:
    their credit was counted in the learner that died. A service whose process lives
    but whose liveliness token stays gone (``watch`` subscribes to the run's tokens; see
    :class:`services.supervision.Liveliness`) is killed, and so started again too.
    ``check_pool`` looks at the Ray actors every few seconds.
    :class:`LaunchError` when a service crash-loops
    (:class:`services.supervision.RestartPolicy`).
    """
    supervisor = _Supervisor(
        services, run_dir, start, listed, restarts_total, policy, liveliness or Liveliness()
    )
    subscriber = watch(supervisor.on_token) if watch is not None else None
    next_pool_check = time.monotonic() + RAY_CHECK_EVERY
    try:
        while not done.wait(0.25):
            now = time.monotonic()
            if check_pool is not None and now >= next_pool_check:
                check_pool()
                next_pool_check = time.monotonic() + RAY_CHECK_EVERY
            if supervisor.look(now, done):
                return
    finally:
        if subscriber is not None:
            subscriber.undeclare()


class _Supervisor:
    """One look at every service per call of :meth:`look`; what :func:`supervise` loops."""

    def __init__(
        self,
        services: list[ServiceProcess],
        run_dir: Path,
        start: Callable[[ServiceProcess], None],
        listed: Callable[[], None],
        restarts_total: Counter,
        policy: RestartPolicy,
        liveliness: Liveliness,
    ):
        self.services = services
        self.run_dir = run_dir
        self.start = start
        self.listed = listed
        self.restarts_total = restarts_total
        self.policy = policy
        self.liveliness = liveliness
        self.due: dict[str, float] = {}  # services waiting out their back-off: when they start
        self.tokens = {service.token: service.name for service in services}
        self.lock = threading.Lock()  # the liveliness watch calls on_token from zenoh's thread

    def on_token(self, role: str, ident: str, alive: bool) -> None:
        if (name := self.tokens.get((role, ident))) is not None:
            with self.lock:
                self.liveliness.changed(name, alive, time.monotonic())

    def look(self, now: float, done: threading.Event) -> bool:
        """Start what is due, kill what stopped answering, schedule what exited; True when
        the run is complete."""
        with self.lock:
            unresponsive = set(self.liveliness.unresponsive(now))
        for service in self.services:
            if service.name in self.due:
                if now >= self.due[service.name]:
                    self._start_again(service, now)
                continue
            assert service.process is not None
            code = service.process.poll()
            if code is None and service.name in unresponsive:
                code = self._kill(service, now)
            if code is None:
                continue
            if done.is_set() or (
                service.role == "learner" and code == 0 and _completed(self.run_dir)
            ):
                return True  # services leave by themselves once the run is done
            self._exited(service, code, now)
        return False

    def _start_again(self, service: ServiceProcess, now: float) -> None:
        del self.due[service.name]
        with self.lock:
            self.liveliness.started(service.name, now)
        self.start(service)
        service.restarts += 1
        self.policy.restarted(service.name)
        self.restarts_total.labels(role=service.role).inc()
        self.listed()

    def _kill(self, service: ServiceProcess, now: float) -> int:
        assert service.process is not None
        with self.lock:
            gone = self.liveliness.gone_for(service.name, now)
        print(
            f"{service.name} (pid {service.process.pid}) lives but its liveliness "
            f"token is gone for {gone:.0f} s; killing it (see {self._log_of(service)})",
            file=sys.stderr,
            flush=True,
        )
        service.process.kill()
        code = service.process.wait()
        with self.lock:
            self.liveliness.started(service.name, now)  # judged again once it is back
        return code

    def _exited(self, service: ServiceProcess, code: int, now: float) -> None:
        try:
            delay = self.policy.exited(service.name, now)
        except CrashLoop as error:
            raise LaunchError(f"{error}; the run stops; see {self._log_of(service)}") from None
        print(
            f"{service.name} exited with code {code}; starting it again in {delay:.0f} s "
            f"(see {self._log_of(service)})",
            file=sys.stderr,
            flush=True,
        )
        self.due[service.name] = now + delay
        if service.role == "learner":
            if "--resume" not in service.command:
                service.command.append("--resume")
            actors = [s for s in self.services if s.role == "actor" and s.name not in self.due]
            stop_all(actors, timeout=10.0)
            for actor in actors:
                self.due[actor.name] = now + delay

    def _log_of(self, service: ServiceProcess) -> Path:
        return self.run_dir / "logs" / f"{service.name}.log"


def _completed(run_dir: Path) -> bool:
    try:
        summary = json.loads((run_dir / "summary.json").read_text())
    except (OSError, json.JSONDecodeError):
        return False
    return summary.get("status") == "completed"
