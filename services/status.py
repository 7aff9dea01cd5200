"""What a running system is doing, read from the bus and the services' metrics.

``early status RUN_DIR`` looks at an embedded run (its ``services.json`` names the
hub and each service's metrics page); ``early status --connect ENDPOINT --run R``
looks at any run on a router it can reach, from the bus alone::

    status = observe_run(Path("runs/nav-1-early-0"))
    print(status.learner.env_step if status.learner else "no learner status yet")
    for service in status.services:
        print(service.role, service.name, service.alive)

The bus gives who is alive (liveliness tokens), the learner's progress and the
broker's pending queries with the demonstrator holding each (their status messages);
the metrics pages give each service's counters, CPU and memory, and two scrapes a
listening window apart give its rates. It takes only statuses sealed with the run's
key when it has the key: ``$EARLY_RUN_KEY``, or the ``run_key`` file a live embedded
run keeps in its directory; without, it shows them as the bus says.
"""

from __future__ import annotations

import contextlib
import json
import os
import threading
import time
import urllib.request
from collections.abc import Callable
from dataclasses import asdict, dataclass, field
from pathlib import Path
from typing import Any

from prometheus_client.parser import text_string_to_metric_families

from early.run_dir import BROKER_STATE_FILE
from services.bus import BusConfig, Keys, RejectCounter, open_session, run_name_for, subscribe
from services.learner.demonstrators import absence_note
from services.messages import BrokerStatus, LearnerStatus
from services.seal import RUN_KEY_FILE, Seal, run_key_from_environment

SPARK = "▁▂▃▄▅▆▇█"

# Per role, the counter whose rate says how busy the service is, and its unit.
RATE_OF = {
    "learner": ("early_learner_updates_total", "updates/s"),
    "actor": ("early_actor_env_steps_total", "steps/s"),
    "demonstrator": ("early_oracle_demos_sent_total", "demos/s"),
    "broker": ("early_broker_episodes_total", "episodes/s"),
}


@dataclass
class ServiceState:
    """One service as ``services.json`` lists it, and how it answers now."""

    role: str
    name: str
    pid: int | None
    host: str | None
    alive: bool
    restarts: int = 0
    rate: float | None = None
    rate_unit: str = ""
    cpu_cores: float | None = None  # CPU seconds per second over the window
    memory_mb: float | None = None


@dataclass
class Held:
    """A pending query and the demonstrator it was sent to (``None``: queued for one)."""

    query_id: str
    demonstrator: str | None
    held_seconds: float | None  # since the request went to ``demonstrator``
    pending_seconds: float  # since the query was made
    attempts: int


@dataclass
class Queries:
    """The broker's view: what is asked and who can answer."""

    pending: int
    budget_remaining: int
    demonstrators_alive: int
    held: list[Held] = field(default_factory=list)  # each pending query, oldest first


@dataclass
class RunStatus:
    run: str
    hub: str
    state: str  # running, completed, interrupted, failed, or not running
    services: list[ServiceState] = field(default_factory=list)
    on_bus: list[str] = field(default_factory=list)  # "role/id" of each liveliness token
    learner: dict[str, Any] | None = None  # the last LearnerStatus, as a dict
    success: list[float] = field(default_factory=list)  # every evaluation so far
    queries: Queries | None = None

    def to_json(self) -> str:
        return json.dumps(asdict(self), indent=2)


def scrape(url: str, timeout: float = 1.0) -> dict[str, float] | None:
    """The unlabelled samples of a /metrics page (labelled ones summed), or None if it
    does not answer."""
    try:
        with urllib.request.urlopen(url, timeout=timeout) as page:
            text = page.read().decode()
    except OSError:
        return None
    values: dict[str, float] = {}
    for family in text_string_to_metric_families(text):
        for sample in family.samples:
            values[sample.name] = values.get(sample.name, 0.0) + sample.value
    return values


def sparkline(values: list[float], width: int = 40) -> str:
    """Success rates in [0, 1] as block characters, the last ``width`` of them."""
    tail = values[-width:]
    return "".join(SPARK[min(int(v * len(SPARK)), len(SPARK) - 1)] for v in tail)


def read_success(run_dir: Path) -> list[float]:
    path = run_dir / "metrics.csv"
    if not path.is_file():
        return []
    lines = path.read_text().splitlines()
    if not lines:
        return []
    column = lines[0].split(",").index("success_rate")
    return [float(line.split(",")[column]) for line in lines[1:] if line.strip()]


def read_held(run_dir: Path) -> list[Held]:
    """The pending queries of the broker's snapshot (``broker_state.json``), their ages
    brought forward from when it was written to now."""
    path = run_dir / BROKER_STATE_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):  # not written yet, or a run from before holdings
        return []
    since = max(0.0, time.time() - float(state.get("updated_at", time.time())))
    return [
        Held(
            query_id=h["query_id"],
            demonstrator=h["worker_id"],
            held_seconds=None if h["held_seconds"] is None else h["held_seconds"] + since,
            pending_seconds=h["pending_seconds"] + since,
            attempts=int(h["attempts"]),
        )
        for h in state.get("holdings", [])
    ]


def run_seal(run_dir: Path | None = None) -> Seal | None:
    """The seal of the run's key: ``$EARLY_RUN_KEY``, else the key a live embedded run
    keeps in ``run_dir`` (None: neither, and nothing is checked)."""
    key = run_key_from_environment()
    if not key and run_dir is not None:
        with contextlib.suppress(OSError):
            key = (run_dir / RUN_KEY_FILE).read_text().strip()
    return Seal(key.encode()) if key else None


@dataclass
class BusView:
    """What a run says on the bus in a listening window."""

    tokens: list[str]  # "role/id" of each liveliness token
    learner: LearnerStatus | None  # its last status
    broker: BrokerStatus | None  # the broker's last status


def listen_to_bus(run: str, bus: BusConfig, seconds: float, seal: Seal | None = None) -> BusView:
    """The liveliness tokens of ``run`` and its learner's and broker's last status within
    ``seconds`` (with a ``seal``, the last ones sealed with it)."""
    keys = Keys(run)
    session = open_session(bus)
    kinds = {keys.status: LearnerStatus, keys.broker_status: BrokerStatus}
    last: dict[str, Any] = {}  # key -> the last status heard on it
    heard = {key: threading.Event() for key in kinds}

    def keep(key: str) -> Callable[[Any], None]:
        def on_status(status: Any) -> None:
            last[key] = status
            heard[key].set()

        return on_status

    try:
        rejected = RejectCounter("status")
        subscribers = [
            subscribe(session, key, kind, keep(key), rejected, seal=seal)
            for key, kind in kinds.items()
        ]
        tokens = sorted(
            "/".join(parsed)
            for reply in session.liveliness().get(keys.alive_any(), timeout=seconds)
            if reply.ok is not None and (parsed := keys.parse_alive(str(reply.ok.key_expr)))
        )
        deadline = time.monotonic() + seconds
        for event in heard.values():
            event.wait(max(0.0, deadline - time.monotonic()))
        for subscriber in subscribers:
            subscriber.undeclare()
    finally:
        session.close()
    return BusView(tokens, last.get(keys.status), last.get(keys.broker_status))


def held_of(status: BrokerStatus) -> list[Held]:
    """The pending queries a broker's status lists, oldest first."""
    return [
        Held(
            query_id=query_id,
            demonstrator=holder or None,
            held_seconds=None if held < 0 else float(held),
            pending_seconds=float(pending),
            attempts=int(attempts),
        )
        for query_id, holder, held, pending, attempts in zip(
            status.held_queries,
            status.held_by,
            status.held_seconds,
            status.pending_seconds,
            status.attempts,
            strict=True,
        )
    ]


def pid_alive(pid: int | None) -> bool:
    if pid is None:
        return False
    try:
        os.kill(pid, 0)
    except (ProcessLookupError, PermissionError):
        return False
    return True


def observe_run(run_dir: Path, window: float = 1.0) -> RunStatus:
    """The status of the embedded run in ``run_dir`` (see the module docstring)."""
    listing_path = run_dir / "services.json"
    summary_path = run_dir / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.is_file() else {}
    if not listing_path.is_file():
        state = summary.get("status", "not running")
        return RunStatus(run=run_dir.name, hub="", state=state, success=read_success(run_dir))
    listing = json.loads(listing_path.read_text())
    entries = listing.get("services", [])
    run = run_name_for(run_dir)
    first = {e["name"]: scrape(e["metrics_url"]) for e in entries if e.get("metrics_url")}
    started = time.monotonic()
    live = summary.get("status") is None
    heard = (
        listen_to_bus(
            run,
            BusConfig(mode="client", connect=listing["hub"].split(",")),
            window,
            run_seal(run_dir),
        )
        if live and listing.get("hub")
        else BusView([], None, None)
    )
    time.sleep(max(0.0, window - (time.monotonic() - started)))
    elapsed = time.monotonic() - started
    states, queries = [], None
    for entry in entries:
        role = entry["role"]
        before, after = first.get(entry["name"]), scrape(entry.get("metrics_url", ""))
        state = ServiceState(
            role=role,
            name=entry["name"],
            pid=entry.get("pid"),
            host=entry.get("host"),
            alive=after is not None or (not entry.get("ray") and pid_alive(entry.get("pid"))),
            restarts=int(entry.get("restarts", 0)),
        )
        if before is not None and after is not None:
            counter, unit = RATE_OF.get(role, ("", ""))
            if counter in after:
                state.rate = (after[counter] - before.get(counter, 0.0)) / elapsed
                state.rate_unit = unit
            if "process_cpu_seconds_total" in after:
                used = after["process_cpu_seconds_total"] - before["process_cpu_seconds_total"]
                state.cpu_cores = used / elapsed
            if "process_resident_memory_bytes" in after:
                state.memory_mb = after["process_resident_memory_bytes"] / 2**20
        if role == "broker" and after is not None:
            queries = Queries(
                pending=int(after.get("early_queries_pending", 0)),
                budget_remaining=int(after.get("early_demo_budget_remaining", 0)),
                demonstrators_alive=int(after.get("early_demonstrators_alive", 0)),
                # The broker's own word is a second fresher than its snapshot.
                held=read_held(run_dir) if heard.broker is None else held_of(heard.broker),
            )
        states.append(state)
    return RunStatus(
        run=run,
        hub=listing.get("hub", ""),
        state=summary.get("status", "running" if any(s.alive for s in states) else "not running"),
        services=states,
        on_bus=heard.tokens,
        learner=None if heard.learner is None else _status_dict(heard.learner),
        success=read_success(run_dir),
        queries=queries,
    )


def observe_remote(run: str, bus: BusConfig, window: float = 1.0) -> RunStatus:
    """The status of ``run`` from the bus alone (a router or hub ``bus`` connects to)."""
    heard = listen_to_bus(run, bus, window, run_seal())
    broker = heard.broker
    return RunStatus(
        run=run,
        hub=",".join(bus.connect or bus.file_endpoints("connect") or bus.listen),
        state="running" if heard.tokens else "not running",
        on_bus=heard.tokens,
        learner=None if heard.learner is None else _status_dict(heard.learner),
        queries=None
        if broker is None
        else Queries(
            pending=broker.pending,
            budget_remaining=max(0, broker.budget - broker.answered - broker.pending),
            demonstrators_alive=broker.demonstrators,
            held=held_of(broker),
        ),
    )


def _status_dict(status: LearnerStatus) -> dict[str, Any]:
    fields = ("env_step", "total_steps", "updates", "success_rate", "demos_used")
    view = {name: getattr(status, name) for name in fields}
    view |= {
        "demo_budget": status.demo_budget,
        "steps_per_second": round(status.steps_per_second, 1),
        "done": status.done,
        "demonstrators": status.demonstrators,
        "no_demonstrator": round(status.no_demonstrator, 1),
    }
    return view


def describe_held(held: Held) -> str:
    """One pending query as a line: who holds it since when, or how long it has queued."""
    tries = f"attempt {held.attempts}" if held.attempts else "not sent yet"
    if held.demonstrator is None or held.held_seconds is None:
        return f"{held.query_id} queued for {held.pending_seconds:.0f} s ({tries})"
    return (
        f"{held.query_id} held by {held.demonstrator} for {held.held_seconds:.0f} s "
        f"({tries}, pending {held.pending_seconds:.0f} s)"
    )


def render(status: RunStatus) -> Any:
    """A rich renderable of ``status``: the learner's line, a success sparkline, the
    broker's queries and a table of the services."""
    from rich.console import Group
    from rich.table import Table
    from rich.text import Text

    lines: list[Any] = [Text(f"run {status.run}: {status.state}   hub {status.hub or '-'}")]
    if status.learner:
        ls = status.learner
        success = "-" if ls["success_rate"] < 0 else f"{ls['success_rate']:.3f}"
        lines.append(
            Text(
                f"learner: step {ls['env_step']:,} of {ls['total_steps']:,}, "
                f"{ls['updates']:,} updates, {ls['steps_per_second']} steps/s, "
                f"success {success}, demos {ls['demos_used']} of {ls['demo_budget']}"
            )
        )
        note = absence_note(ls["no_demonstrator"], ls["demos_used"], ls["demo_budget"])
        if note:
            lines.append(Text(f"learner: {note}", style="bold red"))
    if status.success:
        lines.append(Text(f"success  {sparkline(status.success)}  last {status.success[-1]:.3f}"))
    if status.queries:
        q = status.queries
        lines.append(
            Text(
                f"queries: {q.pending} pending, {q.budget_remaining} of budget left, "
                f"{q.demonstrators_alive} demonstrators alive"
            )
        )
        for held in q.held:
            lines.append(Text("  " + describe_held(held)))
    if status.services:
        table = Table("role", "name", "host", "pid", "alive", "restarts", "rate", "cpu", "MB")
        for s in status.services:
            table.add_row(
                s.role,
                s.name,
                s.host or "local",
                "-" if s.pid is None else str(s.pid),
                "[green]yes[/]" if s.alive else "[red]no[/]",
                str(s.restarts),
                "-" if s.rate is None else f"{s.rate:.1f} {s.rate_unit}",
                "-" if s.cpu_cores is None else f"{s.cpu_cores:.2f}",
                "-" if s.memory_mb is None else f"{s.memory_mb:.0f}",
            )
        lines.append(table)
    if status.on_bus:
        lines.append(Text("on the bus: " + ", ".join(status.on_bus)))
    return Group(*lines)
