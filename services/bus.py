"""The zenoh plumbing of a run: sessions, key expressions, safe subscribers, acked sends.

Every service opens one session, declares its publishers and subscribers on the
keys of its run, and speaks only the messages of :mod:`services.messages`::

    session = open_session(BusConfig.hub("tcp/127.0.0.1:7447"))   # or BusConfig.spoke(...)
    keys = Keys("run-42")
    rejected = RejectCounter("learner")
    weights_out = publisher(session, keys.weights, reliable=True)
    weights_out.send(Weights(policy_version=7, tensors=tensors))
    subscribe(session, keys.transitions, TransitionBatch, replay_add, rejected)
    token = declare_alive(session, keys, "learner", "0")

A payload that fails :func:`~services.messages.decode` is counted in
``early_rejected_messages_total{service, kind, reason}``, logged (at most once
per reason per interval) and dropped; so is an exception raised by a handler.
Nothing a peer sends can raise into zenoh's thread or stop a subscriber.

Demos must not be lost, so a demonstrator sends them with a :class:`ReliableSender`,
which resends under the same query id until the learner's :class:`DemoAck` arrives::

    sender = ReliableSender(session, keys.demo_answer, keys.demo_ack, rejected)
    delivery = sender.send(Demo.from_trajectory(query_id, "rrt-0", trajectory))

In a run with a key, each of these takes the run's :class:`~services.seal.Seal`
(``seal=``), and a service's own :class:`~services.service.ServiceRuntime` passes it
to every one.

Topology. Zenoh peers do not forward for one another (there is no peer
link-state routing in zenoh 1.x), so a set of processes on explicit endpoints
needs either a hub, one peer that listens with every other process a client of
it (:meth:`BusConfig.hub` / :meth:`BusConfig.spoke`; a peer routes for its
clients), or a mesh: every peer listens on its own endpoint, connects to one
known peer, and gossip (``gossip=True``) tells it about the others. Multicast
scouting stays off: it crosses into whatever else is on the LAN.
"""

from __future__ import annotations

import itertools
import json
import logging
import random
import re
import socket
import threading
import time
from collections.abc import Callable
from dataclasses import dataclass, field
from pathlib import Path
from typing import Any, Literal, TypeVar

import zenoh
from prometheus_client import REGISTRY, CollectorRegistry, Counter

from services.messages import REASONS, BadMessage, DemoAck, Message, decode, encode
from services.roles import DEMONSTRATOR, DEMONSTRATOR_KINDS, DemonstratorKind
from services.seal import ReplayGuard, Seal, new_sender_id

log = logging.getLogger(__name__)

M = TypeVar("M", bound=Message)

# --------------------------------------------------------------------------- sessions


@dataclass
class BusConfig:
    """How one process joins the bus; :meth:`to_zenoh` is the whole mapping to zenoh's config.

    ``file`` is a zenoh JSON5 config read first, for what this class does not name
    (TLS certificates, timeouts, the session's id): the settings here go over it,
    except that the file's endpoints stand where this config names none. ``extra``
    is inserted last, key path to JSON value, e.g. ``{"connect/timeout_ms": 5000}``.
    """

    mode: Literal["peer", "client"] = "peer"
    listen: list[str] = field(default_factory=list)  # e.g. ["tcp/127.0.0.1:7447"]
    connect: list[str] = field(default_factory=list)
    multicast_scouting: bool = False
    gossip: bool = False
    extra: dict[str, Any] = field(default_factory=dict)
    file: Path | None = None

    def __post_init__(self) -> None:
        if self.mode not in ("peer", "client"):
            raise ValueError(f"mode must be 'peer' or 'client', not {self.mode!r}")
        if self.mode == "client" and not (
            self.connect or self.multicast_scouting or self.file_endpoints("connect")
        ):
            raise ValueError("a client needs an endpoint to connect to")
        if self.mode == "client" and self.listen:
            raise ValueError("a client does not listen; use mode='peer'")
        for endpoint in [*self.listen, *self.connect]:
            if "/" not in endpoint:
                raise ValueError(f"endpoint {endpoint!r} is not of the form 'tcp/host:port'")

    @classmethod
    def hub(cls, endpoint: str) -> BusConfig:
        """The peer every other process of an embedded run connects to."""
        return cls(mode="peer", listen=[endpoint])

    @classmethod
    def spoke(cls, endpoint: str) -> BusConfig:
        """A client of the hub (or of a router) at ``endpoint``."""
        return cls(mode="client", connect=[endpoint])

    def file_endpoints(self, which: Literal["listen", "connect"]) -> list[str]:
        """The ``listen`` or ``connect`` endpoints ``file`` names itself (none without one)."""
        if self.file is None:
            return []
        # Unset, zenoh answers with its per-mode defaults, a dict rather than a list.
        endpoints = json.loads(read_zenoh_config(self.file).get_json(f"{which}/endpoints"))
        return list(endpoints) if isinstance(endpoints, list) else []

    def to_zenoh(self) -> zenoh.Config:
        config = zenoh.Config() if self.file is None else read_zenoh_config(self.file)
        config.insert_json5("mode", json.dumps(self.mode))
        # Always set, even empty: a peer's default is to listen on tcp/[::]:0, every interface.
        listen = [] if self.mode == "client" else self.listen or self.file_endpoints("listen")
        config.insert_json5("listen/endpoints", json.dumps(listen))
        config.insert_json5(
            "connect/endpoints", json.dumps(self.connect or self.file_endpoints("connect"))
        )
        config.insert_json5("scouting/multicast/enabled", json.dumps(self.multicast_scouting))
        config.insert_json5("scouting/gossip/enabled", json.dumps(self.gossip))
        for key, value in self.extra.items():
            config.insert_json5(key, json.dumps(value))
        return config


def read_zenoh_config(path: Path) -> zenoh.Config:
    """The zenoh config in ``path``; ``ValueError`` naming the file when zenoh refuses it."""
    try:
        return zenoh.Config.from_file(str(path))
    except zenoh.ZError as err:
        raise ValueError(f"{path}: not a zenoh config: {err}") from None


_zenoh_logging = threading.Lock()
_zenoh_logging_done = False


def open_session(config: BusConfig | None = None) -> zenoh.Session:
    """Open a zenoh session; ``RUST_LOG=info`` turns on zenoh's own logs.

    A peer whose ``connect`` endpoint is not up yet opens anyway and keeps
    trying in the background; a client raises ``zenoh.ZError`` at once.
    """
    global _zenoh_logging_done
    with _zenoh_logging:
        if not _zenoh_logging_done:
            zenoh.try_init_log_from_env()
            _zenoh_logging_done = True
    return zenoh.open((config or BusConfig()).to_zenoh())


def ephemeral_ports() -> tuple[int, int]:
    """The range the kernel draws ports from for outgoing connections and ``bind(0)``."""
    try:
        low, high = map(int, Path("/proc/sys/net/ipv4/ip_local_port_range").read_text().split())
    except (OSError, ValueError):
        low, high = 32768, 60999  # Linux's default
    return low, high


ANY_ADDRESS = ("0.0.0.0", "::")  # the hosts a socket binds to listen on every interface
_handed_out: set[int] = set()  # ports this process picked, never picked twice
_FIRST_PICKED_PORT = 20000


def free_port(host: str = "127.0.0.1") -> int:
    """A TCP port free now, for a service to listen on, picked below the ephemeral range.

    A port from the ephemeral range (what ``bind(0)`` gives) can be taken, between
    picking it and a service binding it, by any outgoing connection on the machine,
    zenoh's own among them, and a service that loses its port fails to start. Below
    the range only another listener can take it.
    """
    low, _ = ephemeral_ports()
    rng = random.SystemRandom()
    if low - _FIRST_PICKED_PORT > 1000:
        for _ in range(200):
            port = rng.randrange(_FIRST_PICKED_PORT, low)
            if port in _handed_out:
                continue
            with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
                try:
                    probe.bind((host, port))
                except OSError:
                    continue
            _handed_out.add(port)
            return port
    with socket.socket(socket.AF_INET, socket.SOCK_STREAM) as probe:
        probe.bind((host, 0))  # an odd port range: the kernel's pick, with its risk
        return int(probe.getsockname()[1])


def loopback_endpoint() -> str:
    """``tcp/127.0.0.1:<free port>``, for embedded runs and tests."""
    return f"tcp/127.0.0.1:{free_port()}"


# --------------------------------------------------------------------------- keys

_FORBIDDEN = set("/*$?#")


def check_chunk(what: str, value: str) -> str:
    """``value`` if it can be one chunk of a key expression; raise ``ValueError`` if not."""
    if not isinstance(value, str) or not value:
        raise ValueError(f"{what} must be a non-empty string, not {value!r}")
    if _FORBIDDEN & set(value) or value.startswith("@") or value != value.strip():
        raise ValueError(f"{what} {value!r} may not contain / * $ ? # or start with @ or a space")
    return value


def run_name_for(run_dir: Path) -> str:
    """A zenoh-safe run name from the run directory's name."""
    return re.sub(r"[^A-Za-z0-9_.-]", "_", run_dir.resolve().name) or "run"


class Keys:
    """The key expressions of one run; every service of the run derives its keys here.

    >>> Keys("run-42").demo_request("rrt-0")
    'early/run-42/demo/request/rrt-0'
    """

    def __init__(self, run: str):
        self.run = check_chunk("run name", run)
        self.root = f"early/{run}"

    @property
    def transitions(self) -> str:
        return f"{self.root}/transitions"

    @property
    def episodes(self) -> str:
        return f"{self.root}/episodes"

    @property
    def weights(self) -> str:
        return f"{self.root}/weights"

    def demo_request(self, worker: str) -> str:
        """Where the broker addresses one demonstrator."""
        return f"{self.root}/demo/request/{check_chunk('worker id', worker)}"

    @property
    def demo_requests(self) -> str:
        """Every demonstrator's requests (the learner learns the issued query ids here)."""
        return f"{self.root}/demo/request/*"

    @property
    def demo_answer(self) -> str:
        return f"{self.root}/demo/answer"

    @property
    def demo_ack(self) -> str:
        return f"{self.root}/demo/ack"

    @property
    def demo_return(self) -> str:
        """Requests given back unanswered (a teaching station whose page closed)."""
        return f"{self.root}/demo/return"

    @property
    def task_load(self) -> str:
        """NASA-TLX forms from teaching stations, for the learner."""
        return f"{self.root}/task_load/form"

    @property
    def task_load_ack(self) -> str:
        return f"{self.root}/task_load/ack"

    @property
    def broker_status(self) -> str:
        """The broker's history and budget, for teaching stations to draw."""
        return f"{self.root}/broker/status"

    def credit(self, actor: str) -> str:
        return f"{self.root}/credit/{check_chunk('actor id', actor)}"

    @property
    def status(self) -> str:
        return f"{self.root}/status"

    def alive(self, role: str, ident: str) -> str:
        return f"{self.root}/alive/{check_chunk('role', role)}/{check_chunk('id', ident)}"

    def demonstrator(self, kind: DemonstratorKind, ident: str) -> str:
        """The ``DEMONSTRATOR`` token of ``ident``, which names its kind (a chunk before the id)."""
        if kind not in DEMONSTRATOR_KINDS:
            raise ValueError(
                f"{kind!r} is not a demonstrator kind: {', '.join(DEMONSTRATOR_KINDS)}"
            )
        return f"{self.root}/alive/{DEMONSTRATOR}/{kind}/{check_chunk('id', ident)}"

    def alive_any(self, role: str | None = None) -> str:
        """The liveliness tokens of every ``role`` process, or of every process."""
        if role is None:
            return f"{self.root}/alive/**"
        return f"{self.root}/alive/{check_chunk('role', role)}/**"

    def parse_alive(self, key: str) -> tuple[str, str] | None:
        """``(role, id)`` of a liveliness key of this run, ``None`` for any other key."""
        prefix = f"{self.root}/alive/"
        parts = str(key).removeprefix(prefix).split("/") if str(key).startswith(prefix) else []
        if len(parts) == 2 and parts[0] != DEMONSTRATOR:
            return parts[0], parts[1]
        demonstrator = self.parse_demonstrator(key)
        return None if demonstrator is None else (DEMONSTRATOR, demonstrator[1])

    def parse_demonstrator(self, key: str) -> tuple[DemonstratorKind, str] | None:
        """``(kind, id)`` of a ``DEMONSTRATOR`` token of this run, ``None`` for any other key."""
        prefix = f"{self.root}/alive/{DEMONSTRATOR}/"
        parts = str(key).removeprefix(prefix).split("/") if str(key).startswith(prefix) else []
        if len(parts) != 2:
            return None
        for kind in DEMONSTRATOR_KINDS:  # the kind as its Literal, not as any string
            if parts[0] == kind:
                return kind, parts[1]
        return None


# --------------------------------------------------------------------------- rejections

# Reasons past the codec's: the handler raised, the codec itself failed, a payload had no
# seal of the run's key, a demo answered no query the broker issued, or one stored already;
# a sealed copy this receiver took before, or one too old to take (services.seal).
RECEIVER_REASONS = ("decode_error", "handler_error", "unsealed", "unknown_query", "duplicate")
RECEIVER_REASONS += ("replayed", "stale")

_counters_lock = threading.Lock()
_counters: dict[int, tuple[CollectorRegistry, Counter]] = {}


def rejected_messages(registry: CollectorRegistry | None = None) -> Counter:
    """The ``early_rejected_messages_total`` counter of ``registry``, created once."""
    registry = REGISTRY if registry is None else registry
    with _counters_lock:
        if id(registry) not in _counters:
            counter = Counter(
                "early_rejected_messages",
                "Bus payloads dropped on receipt, by reason",
                ["service", "kind", "reason"],
                registry=registry,
            )
            _counters[id(registry)] = (registry, counter)  # holding the registry pins its id
        return _counters[id(registry)][1]


class RejectCounter:
    """Counts, and logs at most once per ``log_interval`` per (kind, reason), dropped payloads."""

    def __init__(
        self,
        service: str,
        registry: CollectorRegistry | None = None,
        log_interval: float = 10.0,
    ):
        self.service = service
        self.log_interval = log_interval
        self._registry = REGISTRY if registry is None else registry
        self._counter = rejected_messages(self._registry)
        self._lock = threading.Lock()
        self._last_log: dict[tuple[str, str], float] = {}
        self._suppressed: dict[tuple[str, str], int] = {}

    def expect(self, kind: str) -> None:
        """Give every reason a payload of ``kind`` can be dropped for a series at zero, so
        a rate over it is defined (and alerts can fire) before the first rejection."""
        for reason in (*REASONS, *RECEIVER_REASONS):
            self._counter.labels(self.service, kind, reason)

    def reject(
        self, kind: str, reason: str, detail: str = "", key: str = "", exc_info: bool = False
    ) -> None:
        self._counter.labels(self.service, kind, reason).inc()
        now = time.monotonic()
        with self._lock:
            last = self._last_log.get((kind, reason))
            if last is not None and now - last < self.log_interval:
                self._suppressed[(kind, reason)] = self._suppressed.get((kind, reason), 0) + 1
                return
            self._last_log[(kind, reason)] = now
            suppressed = self._suppressed.pop((kind, reason), 0)
        log.warning(
            "%s dropped a %s message on %s: %s%s%s",
            self.service,
            kind,
            key or "?",
            reason,
            f" ({detail})" if detail else "",
            f"; {suppressed} more like it since the last report" if suppressed else "",
            exc_info=exc_info,
        )

    def count(self, kind: str, reason: str) -> float:
        """How many ``kind`` payloads were dropped for ``reason`` (for tests and status pages)."""
        labels = {"service": self.service, "kind": kind, "reason": reason}
        value = self._registry.get_sample_value("early_rejected_messages_total", labels)
        return value or 0.0


# --------------------------------------------------------------------------- pub / sub


def subscribe(
    session: zenoh.Session,
    key: str,
    message_type: type[M],
    on_message: Callable[[M], None],
    rejected: RejectCounter,
    max_bytes: int | None = None,
    seal: Seal | None = None,
) -> zenoh.Subscriber:
    """Call ``on_message`` with every valid ``message_type`` put on ``key``; drop the rest.

    ``on_message`` runs on a Python thread of zenoh's, one message at a time per
    subscriber: keep it short (append to a queue) or it holds up delivery. With a
    ``seal``, a payload without its seal is dropped as ``unsealed``, and a sealed copy
    taken once already, or sealed too long ago, as ``replayed`` or ``stale``.
    """
    kind = message_type.KIND
    limit = message_type.MAX_BYTES if max_bytes is None else max_bytes
    rejected.expect(kind)
    guard = ReplayGuard()

    def on_sample(sample: zenoh.Sample) -> None:
        where = str(sample.key_expr)
        if sample.kind != zenoh.SampleKind.PUT:
            return  # nobody deletes on our keys; nothing to deliver
        try:
            if len(sample.payload) > limit:  # before copying it out of zenoh
                raise BadMessage("too_large", f"{len(sample.payload)} bytes > {limit}")
            payload = sample.payload.to_bytes()
            if seal is not None:
                attachment = sample.attachment
                sealed = None if attachment is None else attachment.to_bytes()
                opened = seal.opened(payload, where, sealed)
                if opened is None:
                    raise BadMessage("unsealed", "no seal of the run's key")
                if problem := guard.problem(opened, time.time()):
                    raise BadMessage(problem, f"count {opened.count} of its publisher")
            msg = decode(payload, message_type, limit)
        except BadMessage as err:
            rejected.reject(kind, err.reason, err.detail, where)
            return
        except Exception:  # a codec bug: count it as loudly, but keep the subscriber alive
            rejected.reject(kind, "decode_error", key=where, exc_info=True)
            return
        try:
            on_message(msg)
        except Exception:
            rejected.reject(kind, "handler_error", key=where, exc_info=True)

    return session.declare_subscriber(key, on_sample)


# After a publisher first matches, the route can need a moment more (see
# Publisher.wait_matching); twice what a loopback test needed.
MATCH_SETTLE_SECONDS = 0.1


class Publisher:
    """A declared zenoh publisher that sends messages; see :func:`publisher`."""

    def __init__(self, zenoh_publisher: zenoh.Publisher, reliable: bool, seal: Seal | None = None):
        self._pub = zenoh_publisher
        self.reliable = reliable
        self.seal = seal
        self._sealed_key = str(zenoh_publisher.key_expr)  # what the seal covers, made once
        self._sender = new_sender_id()
        self._counts = itertools.count()  # next() is atomic: a resend thread may put too

    @property
    def key(self) -> str:
        return str(self._pub.key_expr)

    def send(self, msg: Message) -> int:
        """Encode and publish ``msg``; the number of bytes put."""
        payload = encode(msg)
        self.put(payload)
        return len(payload)

    def put(self, payload: bytes | bytearray | zenoh.ZBytes) -> None:
        """Publish bytes already encoded (a resend, a :class:`~services.learner.weights.
        WeightsWire` payload, or a test's malformed payload); zenoh copies a bytearray."""
        if self.seal is None:
            self._pub.put(payload)
            return
        raw = payload.to_bytes() if isinstance(payload, zenoh.ZBytes) else payload
        seal = self.seal.of(raw, self._sealed_key, self._sender, next(self._counts), time.time())
        self._pub.put(payload, attachment=seal)

    @property
    def matching(self) -> bool:
        """Whether any subscriber matches the key right now."""
        return bool(self._pub.matching_status)

    def wait_matching(self, timeout: float, settle: float = MATCH_SETTLE_SECONDS) -> bool:
        """Wait until a subscriber matches and the route settles; a put before may reach no one.

        Matching is what the neighbouring node believes: between peers that do not
        mesh (see the module docstring) it was seen true while nothing arrived, and
        even between two directly connected peers a put right after the match was
        lost 4 times in 200 fresh sessions (none in 200 with 50 ms to settle).
        Only an ack (:class:`ReliableSender`) proves delivery end to end.
        """
        matched = threading.Event()
        listener = self._pub.declare_matching_listener(
            lambda status: matched.set() if status.matching else None
        )
        try:  # listen first, then look: a match between the two is not missed
            if not (self.matching or matched.wait(timeout)):
                return False
        finally:
            listener.undeclare()
        time.sleep(settle)
        return True

    def close(self) -> None:
        self._pub.undeclare()


def publisher(
    session: zenoh.Session,
    key: str,
    reliable: bool,
    priority: zenoh.Priority | None = None,
    seal: Seal | None = None,
) -> Publisher:
    """Declare a publisher: ``reliable`` for anything that must not be lost.

    Reliable publishers (demos, requests, acks, weights, credit, summaries) use
    reliable transport and ``BLOCK`` congestion control: a full queue makes
    ``put`` wait rather than drop (``DROP`` lost 17% of a fast burst on loopback).
    A ``seal`` is attached to every payload (see :class:`Seal`).
    Best-effort publishers (roll-out transitions) use ``DROP`` at a lower priority:
    an actor that outruns the learner should lose off-policy data rather than stall
    its own loop, the loss is visible in :attr:`TransitionBatch.seq`, and credit
    bounds how far an actor runs ahead anyway.
    """
    if reliable:
        zpub = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.BLOCK,
            reliability=zenoh.Reliability.RELIABLE,
            priority=priority or zenoh.Priority.DATA,
        )
    else:
        zpub = session.declare_publisher(
            key,
            congestion_control=zenoh.CongestionControl.DROP,
            reliability=zenoh.Reliability.BEST_EFFORT,
            priority=priority or zenoh.Priority.DATA_LOW,
        )
    return Publisher(zpub, reliable, seal)


# --------------------------------------------------------------------------- liveliness


def declare_alive(
    session: zenoh.Session, keys: Keys, role: str, ident: str
) -> zenoh.LivelinessToken:
    """A token that others see while this session lives (and that vanishes when it dies).

    Keep a reference: zenoh undeclares a token as soon as the object is dropped.
    """
    return session.liveliness().declare_token(keys.alive(role, ident))


def declare_demonstrator(
    session: zenoh.Session, keys: Keys, kind: DemonstratorKind, ident: str
) -> zenoh.LivelinessToken:
    """A demonstrator's token: it takes requests while the token lives (keep a reference)."""
    return session.liveliness().declare_token(keys.demonstrator(kind, ident))


def watch_alive(
    session: zenoh.Session,
    keys: Keys,
    on_change: Callable[[str, str, bool], None],
    role: str | None = None,
) -> zenoh.Subscriber:
    """Call ``on_change(role, id, alive)`` for every token of the run, present ones included."""
    return _watch(session, keys.alive_any(role), keys.parse_alive, on_change)


def watch_demonstrators(
    session: zenoh.Session, keys: Keys, on_change: Callable[[DemonstratorKind, str, bool], None]
) -> zenoh.Subscriber:
    """Call ``on_change(kind, id, alive)`` for every demonstrator's token, present ones included."""
    return _watch(session, keys.alive_any(DEMONSTRATOR), keys.parse_demonstrator, on_change)


def _watch(
    session: zenoh.Session,
    key_expr: str,
    parse: Callable[[str], tuple[Any, str] | None],
    on_change: Callable[[Any, str, bool], None],
) -> zenoh.Subscriber:
    def on_sample(sample: zenoh.Sample) -> None:
        parsed = parse(str(sample.key_expr))
        if parsed is None:
            return
        try:
            on_change(*parsed, sample.kind == zenoh.SampleKind.PUT)
        except Exception:
            log.exception("liveliness handler failed on %s", sample.key_expr)

    return session.liveliness().declare_subscriber(key_expr, on_sample, history=True)


# --------------------------------------------------------------------------- acked sends


class DeliveryFailed(RuntimeError):
    """No ack came: ``reason`` is ``"no_ack"`` (attempts used up) or ``"cancelled"``."""

    def __init__(self, query_id: str, attempts: int, reason: str):
        super().__init__(f"{query_id}: {reason} after {attempts} attempt(s)")
        self.query_id = query_id
        self.attempts = attempts
        self.reason = reason


@dataclass(frozen=True)
class Delivery:
    """An acknowledged send: the ack, how many times it took, and how long."""

    ack: DemoAck
    attempts: int
    seconds: float


class _Slot:
    def __init__(self) -> None:
        self.done = threading.Event()
        self.ack: DemoAck | None = None
        self.cancelled = False


class AckWaiter:
    """Subscribes to acks once; each sending thread waits for the ack of its own query id."""

    def __init__(
        self, session: zenoh.Session, key: str, rejected: RejectCounter, seal: Seal | None = None
    ):
        self._lock = threading.Lock()
        self._slots: dict[str, _Slot] = {}
        self._sub = subscribe(session, key, DemoAck, self._on_ack, rejected, seal=seal)

    def expect(self, query_id: str) -> _Slot:
        """Start waiting for ``query_id``; call it before sending, so no ack is early."""
        with self._lock:
            if query_id in self._slots:
                raise ValueError(f"{query_id} is already waiting for an ack")
            slot = self._slots[query_id] = _Slot()
            return slot

    def forget(self, query_id: str) -> None:
        with self._lock:
            self._slots.pop(query_id, None)

    def cancel(self, query_id: str | None = None) -> None:
        """Wake the waiter of ``query_id`` (of every query when ``None``) with no ack."""
        with self._lock:
            slots = list(self._slots.values()) if query_id is None else [self._slots.get(query_id)]
        for slot in slots:
            if slot is not None:
                slot.cancelled = True
                slot.done.set()

    def _on_ack(self, ack: DemoAck) -> None:
        with self._lock:
            slot = self._slots.get(ack.query_id)
        if slot is not None and slot.ack is None:  # later acks of resent copies change nothing
            slot.ack = ack
            slot.done.set()

    def close(self) -> None:
        self.cancel()
        self._sub.undeclare()


class ReliableSender:
    """Publish a message and resend it, same query id, until its ack arrives.

    ``attempts=None`` resends until :meth:`cancel`; a ``seal`` seals every copy sent and
    lets only sealed acks count (a forged one would stop the resends of a demo never
    stored). The receiver must be idempotent by query id (the learner's ``DemoStore.add``
    is) and ack every copy, duplicates included, since an ack can be lost as well as a demo.
    """

    def __init__(
        self,
        session: zenoh.Session,
        key: str,
        ack_key: str,
        rejected: RejectCounter,
        ack_timeout: float = 2.0,
        attempts: int | None = 5,
        seal: Seal | None = None,
    ):
        if attempts is not None and attempts < 1:
            raise ValueError("attempts must be at least 1 (or None: until cancelled)")
        self.ack_timeout = ack_timeout
        self.attempts = attempts
        # The ack subscriber first: by the time the demo route has matched, the ack
        # route (declared earlier) has had at least as long to reach the receiver.
        self._acks = AckWaiter(session, ack_key, rejected, seal)
        self._out = publisher(session, key, reliable=True, seal=seal)

    def wait_matching(self, timeout: float) -> bool:
        """Wait until a receiver matches; a first copy sent before may reach no one.

        Not needed for delivery (an unmatched copy only costs one resend), but a
        caller that counts attempts wants the route there first.
        """
        return self._out.wait_matching(timeout)

    def send(self, msg: Message) -> Delivery:
        """Block until ``msg`` (it has a ``query_id``) is acked; :class:`DeliveryFailed` if not."""
        query_id = getattr(msg, "query_id", None)
        if not isinstance(query_id, str):
            raise TypeError(f"a {type(msg).__name__} has no query id to be acked by")
        payload = encode(msg)  # once: every copy is the same bytes
        slot = self._acks.expect(query_id)
        start = time.monotonic()
        try:
            attempt = 0
            while True:
                attempt += 1
                self._out.put(payload)
                slot.done.wait(self.ack_timeout)
                if slot.ack is not None:
                    return Delivery(slot.ack, attempt, time.monotonic() - start)
                if slot.cancelled:
                    raise DeliveryFailed(query_id, attempt, "cancelled")
                if self.attempts is not None and attempt >= self.attempts:
                    raise DeliveryFailed(query_id, attempt, "no_ack")
                log.info("no ack for %s after %.1f s: resending", query_id, self.ack_timeout)
        finally:
            self._acks.forget(query_id)

    def cancel(self, query_id: str | None = None) -> None:
        """Make :meth:`send` of ``query_id`` (of everything when ``None``) give up now."""
        self._acks.cancel(query_id)

    def close(self) -> None:
        self._acks.close()
        self._out.close()
