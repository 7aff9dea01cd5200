"""Who is asked for which demo, and when to ask again: the broker's decisions, without a bus.

A :class:`Dispatcher` holds the queries in flight and the demonstrators it knows. Every
event goes in as a method call with the time, and what to send comes out; nothing here
sleeps, opens a socket or reads a clock, so every policy below is a unit test away::

    d = Dispatcher(budget=2, request_timeout=30.0)
    d.on_worker_up("rrt-0", now=0.0)                    # [] (nothing to do yet)
    [send] = d.on_query("q0001", feature, now=1.0)      # Send(worker_id="rrt-0", attempt=1, ..)
    d.on_query("q0002", feature, now=2.0)               # [] (rrt-0 is busy: queued)
    d.on_tick(now=31.0)                                 # [Send("rrt-0", "q0001", attempt=2, ..)]
    ack = d.on_ack("q0001", stored=True, now=32.0)      # AckResult("answered", [Send(.. q0002)])
    d.on_demo("q0001", "rrt-0", length=31)              # the demo's facts, for queries.csv
    [record] = d.pop_records(now=32.0)                  # Answered(query_id="q0001", ...)

The policy:

- A worker holds at most one request of ours at a time; queries wait in a queue (resends
  first) until a live worker is free.
- A request is resent, same query id and ``attempt + 1``, when it times out or when its
  worker's liveliness token goes. A resend prefers a free worker that has not had the
  query yet, and falls back to one that has (then it is the only one free).
- On a timeout the old worker counts as free again: it may still answer (the ack settles
  the query whoever sends it), and one stuck worker must not hold a query forever.
- The first ``DemoAck`` with ``stored=True`` answers a query; later acks (copies that
  crossed a resend) and acks for ids we never issued change nothing. ``stored=False`` is
  the learner refusing that copy: the query stays in flight and the timeout resends it.
- ``len(pending) + len(answered) <= budget`` always; :meth:`on_query` refuses to break it.
- A demonstrator may give a request back (:meth:`on_return`, a person closed the teaching
  page): it is re-sent at once, same id, ``attempt + 1``; a return from anyone but the
  worker holding the query changes nothing.
- People are slow: requests to teaching stations (demonstrators whose token says
  ``PERSON``, :mod:`services.roles`) time out after ``human_timeout``. With
  ``fallback_after`` set (a mixed run) people come first and a planner may take a query
  only once it has been pending that long::

    d = Dispatcher(budget=5, request_timeout=30.0, human_timeout=600.0, fallback_after=120.0)
    d.on_worker_up("alice", now=0.0, kind=PERSON)
"""

from __future__ import annotations

from collections import deque
from dataclasses import dataclass, field
from typing import Any, Literal

import numpy as np

from early.envs import OBS_DIM
from services.roles import PERSON, PLANNER, DemonstratorKind

SendReason = Literal["new", "timeout", "worker_lost", "restart", "returned"]

AckOutcome = Literal["answered", "duplicate", "unknown", "refused"]


class BudgetExceeded(RuntimeError):
    """A query beyond the demo budget: a bug in the caller, never something to send."""


@dataclass(frozen=True)
class Send:
    """One :class:`~services.messages.DemoRequest` to publish to ``worker_id``."""

    worker_id: str
    query_id: str
    feature: np.ndarray
    attempt: int  # 1 for the first request of a query, + 1 for every resend
    reason: SendReason
    timeout: float  # seconds the worker has before the request is resent elsewhere
    info: dict[str, Any]  # what the caller attached to the query (env step, issue time, ..)


@dataclass(frozen=True)
class DemoFacts:
    """What the broker saw of a demo on the bus: who made it, how long it is."""

    worker_id: str
    length: int
    meta: dict[str, Any] = field(default_factory=dict)


@dataclass
class Pending:
    """A query in flight: assigned to ``worker`` (or queued when ``None``)."""

    query_id: str
    feature: np.ndarray
    issued: float  # when the query was made, the start of its latency
    info: dict[str, Any] = field(default_factory=dict)
    attempts: int = 0
    worker: str | None = None
    deadline: float | None = None  # when the current request times out
    sent: float | None = None  # when the current request went to ``worker``
    tried: list[str] = field(default_factory=list)  # workers sent a copy, in order
    next_reason: SendReason = "new"
    demo: DemoFacts | None = None  # the first copy of its demo seen on the bus


@dataclass
class Answered:
    """An answered query: what ``queries.csv`` records of it."""

    query_id: str
    feature: np.ndarray
    info: dict[str, Any]
    attempts: int
    latency: float  # seconds from the query to its first stored ack
    answered_at: float
    worker_id: str | None  # the assigned worker, until the demo itself is seen
    demo: DemoFacts | None = None
    recorded: bool = False

    @property
    def demo_length(self) -> int | None:
        return None if self.demo is None else self.demo.length


@dataclass(frozen=True)
class Holding:
    """Who holds a pending query now, and for how long (``early status`` shows it)."""

    query_id: str
    worker_id: str | None  # None while it waits in the queue for a free demonstrator
    held_seconds: float | None  # since the current request went to ``worker_id``
    pending_seconds: float  # since the query was made
    attempts: int


@dataclass(frozen=True)
class AckResult:
    """What an ack did (``outcome`` labels a counter) and the requests it freed up."""

    outcome: AckOutcome
    sends: list[Send]


@dataclass
class _Worker:
    kind: DemonstratorKind
    busy: str | None = None  # the query id it holds
    idle_since: float = 0.0


class Dispatcher:
    """The pending table and the assignment and retry policy of the query broker."""

    def __init__(
        self,
        budget: int,
        request_timeout: float,
        record_grace: float = 5.0,
        human_timeout: float | None = None,
        fallback_after: float | None = None,
    ):
        if budget < 0:
            raise ValueError(f"budget must not be negative, got {budget}")
        for name, value in (
            ("request_timeout", request_timeout),
            ("human_timeout", human_timeout),
            ("fallback_after", fallback_after),
        ):
            if value is not None and value <= 0:
                raise ValueError(f"{name} must be positive, got {value}")
        self.budget = budget
        self.request_timeout = request_timeout
        self.human_timeout = request_timeout if human_timeout is None else human_timeout
        self.fallback_after = fallback_after
        # The broker hears the demo itself (its length goes into queries.csv) and the ack on
        # separate subscriptions; the ack usually comes last, but a record waits this long.
        self.record_grace = record_grace
        self.pending: dict[str, Pending] = {}
        self.answered: dict[str, Answered] = {}
        self.queue: deque[str] = deque()
        self.workers: dict[str, _Worker] = {}

    # ----------------------------------------------------------------- what it knows

    @property
    def in_flight(self) -> int:
        return len(self.pending)

    @property
    def remaining(self) -> int:
        """Demos that may still be asked for: the budget less pending and answered."""
        return self.budget - len(self.pending) - len(self.answered)

    @property
    def alive(self) -> list[str]:
        return sorted(self.workers)

    def holdings(self, now: float) -> list[Holding]:
        """Each pending query, oldest first, with the demonstrator holding it."""
        return [
            Holding(
                e.query_id,
                e.worker,
                None if e.sent is None else now - e.sent,
                now - e.issued,
                e.attempts,
            )
            for e in sorted(self.pending.values(), key=lambda e: e.issued)
        ]

    def busy_with(self, worker_id: str) -> str | None:
        worker = self.workers.get(worker_id)
        return None if worker is None else worker.busy

    # ----------------------------------------------------------------- events

    def on_query(
        self, query_id: str, feature: np.ndarray, now: float, info: dict[str, Any] | None = None
    ) -> list[Send]:
        """A new query: queue it and send it if a worker is free."""
        if query_id in self.pending or query_id in self.answered:
            raise ValueError(f"query id {query_id} was issued already")
        if self.remaining <= 0:
            raise BudgetExceeded(f"{query_id}: the budget of {self.budget} demos is spent")
        self.pending[query_id] = Pending(
            query_id, np.array(feature, dtype=np.float32, copy=True), now, dict(info or {})
        )
        self.queue.append(query_id)
        return self._assign(now)

    def on_worker_up(
        self, worker_id: str, now: float, kind: DemonstratorKind = PLANNER
    ) -> list[Send]:
        """A demonstrator's token, of ``kind``, appeared: it is free (a repeated token
        changes nothing)."""
        if worker_id not in self.workers:
            self.workers[worker_id] = _Worker(kind, idle_since=now)
        return self._assign(now)

    def on_worker_down(self, worker_id: str, now: float) -> list[Send]:
        """A demonstrator's token vanished: its request, if any, goes to someone else."""
        worker = self.workers.pop(worker_id, None)
        if worker is None or worker.busy is None:
            return []
        entry = self.pending[worker.busy]
        self._requeue(entry, "worker_lost")
        return self._assign(now)

    def on_ack(self, query_id: str, stored: bool, now: float) -> AckResult:
        """The learner's ack: the first stored one answers the query and frees its worker."""
        if query_id in self.answered:
            return AckResult("duplicate", [])
        entry = self.pending.get(query_id)
        if entry is None:
            return AckResult("unknown", [])
        if not stored:
            return AckResult("refused", [])
        del self.pending[query_id]
        if entry.worker is None:  # answered by an earlier copy while queued for a resend
            self.queue.remove(query_id)
        else:
            self._free(entry.worker, now)
        if entry.demo is not None:
            maker = entry.demo.worker_id
        else:  # the best guess until the demo is seen: the last worker asked
            maker = entry.tried[-1] if entry.tried else None
        self.answered[query_id] = Answered(
            query_id=query_id,
            feature=entry.feature,
            info=entry.info,
            attempts=entry.attempts,
            latency=now - entry.issued,
            answered_at=now,
            worker_id=maker,
            demo=entry.demo,
        )
        return AckResult("answered", self._assign(now))

    def on_return(self, query_id: str, worker_id: str, now: float) -> list[Send]:
        """``worker_id`` gave ``query_id`` back unanswered: send it again, same id, at once."""
        entry = self.pending.get(query_id)
        if entry is None or entry.worker != worker_id:
            return []  # answered, timed out or re-sent already: the return is stale
        self._free(worker_id, now)
        self._requeue(entry, "returned")
        return self._assign(now)

    def on_demo(
        self, query_id: str, worker_id: str, length: int, meta: dict[str, Any] | None = None
    ) -> None:
        """A demo was seen on the bus: remember who made the first copy, for the record."""
        facts = DemoFacts(worker_id, int(length), dict(meta or {}))
        target = self.answered.get(query_id) or self.pending.get(query_id)
        if target is not None and target.demo is None:
            target.demo = facts
            if isinstance(target, Answered):
                target.worker_id = worker_id

    def on_tick(self, now: float) -> list[Send]:
        """Resend every request whose deadline has passed."""
        expired = [e for e in self.pending.values() if e.deadline is not None and e.deadline <= now]
        for entry in sorted(expired, key=lambda e: e.issued, reverse=True):
            assert entry.worker is not None
            self._free(entry.worker, now)
            self._requeue(entry, "timeout")  # oldest ends up first in the queue
        # In a mixed run a query may have waited long enough for a planner to take it.
        return self._assign(now) if expired or self.fallback_after is not None else []

    def pop_records(self, now: float) -> list[Answered]:
        """Answered queries ready for ``queries.csv``: their demo seen, or waited for enough."""
        ready = []
        for record in self.answered.values():
            if record.recorded:
                continue
            if record.demo is not None or now - record.answered_at >= self.record_grace:
                record.recorded = True
                ready.append(record)
        return ready

    # ----------------------------------------------------------------- the policy

    def _is_person(self, worker_id: str) -> bool:
        return self.workers[worker_id].kind == PERSON

    def _requeue(self, entry: Pending, reason: SendReason) -> None:
        entry.worker, entry.deadline, entry.sent, entry.next_reason = None, None, None, reason
        self.queue.appendleft(entry.query_id)  # a resend is older than anything queued

    def _free(self, worker_id: str, now: float) -> None:
        worker = self.workers.get(worker_id)
        if worker is not None:
            worker.busy, worker.idle_since = None, now

    def _eligible(self, entry: Pending, worker_id: str, now: float) -> bool:
        if self.fallback_after is None or self._is_person(worker_id):
            return True
        return now - entry.issued >= self.fallback_after

    def _assign(self, now: float) -> list[Send]:
        sends = []
        for query_id in list(self.queue):  # oldest first; resends are at the front
            free = [w for w, s in self.workers.items() if s.busy is None]
            if not free:
                break
            entry = self.pending[query_id]
            free = [w for w in free if self._eligible(entry, w, now)]
            if not free:
                continue  # a mixed run's planner waits; a younger query may suit a person
            self.queue.remove(query_id)
            # A person first in a mixed run, then someone new (a worker that timed out may be
            # stuck), then the longest idle.
            worker_id = min(
                free,
                key=lambda w: (
                    self.fallback_after is not None and not self._is_person(w),
                    w in entry.tried,
                    self.workers[w].idle_since,
                    w,
                ),
            )
            sends.append(self._send(entry, worker_id, now))
        return sends

    def _send(self, entry: Pending, worker_id: str, now: float) -> Send:
        entry.attempts += 1
        timeout = self.human_timeout if self._is_person(worker_id) else self.request_timeout
        entry.worker, entry.deadline, entry.sent = worker_id, now + timeout, now
        if worker_id not in entry.tried:
            entry.tried.append(worker_id)
        self.workers[worker_id].busy = entry.query_id
        reason, entry.next_reason = entry.next_reason, "timeout"
        return Send(
            worker_id,
            entry.query_id,
            entry.feature.copy(),
            entry.attempts,
            reason,
            timeout,
            dict(entry.info),
        )

    # ----------------------------------------------------------------- snapshots

    def snapshot(self) -> dict[str, Any]:
        """The table as JSON data, for ``broker_state.json`` (see :meth:`restore`)."""
        return {
            "budget": self.budget,
            "pending": [
                {
                    "query_id": e.query_id,
                    "feature": e.feature.tolist(),
                    "attempts": e.attempts,
                    "worker": e.worker,
                    "tried": list(e.tried),
                    "info": _jsonable(e.info),
                }
                for e in self.pending.values()
            ],
            "queued": list(self.queue),
            "answered": [
                {
                    "query_id": a.query_id,
                    "attempts": a.attempts,
                    "worker_id": a.worker_id,
                    "latency_seconds": a.latency,
                }
                for a in self.answered.values()
            ],
            "workers": {w: s.busy for w, s in sorted(self.workers.items())},
        }

    def restore(self, snapshot: dict[str, Any], now: float) -> None:
        """Take back a snapshot's queries after a restart: answered stay answered (their ids
        are never reissued), pending ones are queued again (the learner is idempotent)."""
        if self.pending or self.answered:
            raise RuntimeError("restore into a fresh dispatcher only")
        for a in snapshot.get("answered", []):
            self.answered[a["query_id"]] = Answered(
                a["query_id"],
                np.zeros(OBS_DIM, np.float32),
                {},
                int(a.get("attempts", 0)),
                float(a.get("latency_seconds", 0.0)),
                now,
                a.get("worker_id"),
                recorded=True,  # its row was written before the restart
            )
        for p in snapshot.get("pending", []):
            entry = Pending(
                p["query_id"],
                np.asarray(p["feature"], dtype=np.float32),
                now,
                dict(p.get("info", {})),
                attempts=int(p.get("attempts", 0)),
                tried=list(p.get("tried", [])),
                next_reason="restart" if p.get("attempts") else "new",
            )
            self.pending[entry.query_id] = entry
            self.queue.append(entry.query_id)


def _jsonable(info: dict[str, Any]) -> dict[str, Any]:
    return {k: v for k, v in info.items() if isinstance(v, str | int | float)}
