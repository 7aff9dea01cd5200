"""What actors and demonstrators send the learner, taken in on zenoh's threads.

zenoh calls an :class:`Intake`'s ``on_*`` methods; they check what came, store and ack
each demo at once (an ack never waits for a long evaluation), and queue typed events
(:mod:`services.learner.events`) for the main loop, which alone touches the replay
buffer and SAC::

    intake = Intake(learner, metrics, acks=acks_out, rejected=runtime.rejected)
    intake.subscribe(runtime)                  # requests, transitions, episodes, demos, tokens
    for event in intake.events(wait=0.05):     # the main loop: BatchArrived, DemoStored, ..
        ...
    intake.close()                             # no demo is stored (nor acked) after this

It also follows the demonstrators' tokens, so the service can say when no demo can
come: ``intake.demonstrators_absent(now)``.
"""

from __future__ import annotations

import logging
import queue
import threading
import time
from collections.abc import Iterable, Iterator
from typing import Any

from early.learner import Learner
from services.bus import Publisher, RejectCounter, check_chunk, watch_alive
from services.learner.demonstrators import DemonstratorWatch
from services.learner.events import (
    ActorLiveness,
    BatchArrived,
    DemoStored,
    EpisodeReported,
    LearnerEvent,
)
from services.learner.metrics import LearnerMetrics
from services.messages import Demo, DemoAck, DemoRequest, EpisodeSummary, TransitionBatch
from services.roles import DEMONSTRATOR
from services.service import ServiceRuntime

log = logging.getLogger(__name__)


class Intake:
    """Transitions, episode summaries, demos and tokens in; typed events out to the main loop.

    ``issued`` holds the query ids the broker asked demos for before this learner started:
    a demo answers one of those or one of the requests heard since, or none.
    """

    def __init__(
        self,
        learner: Learner,
        metrics: LearnerMetrics,
        acks: Publisher,
        rejected: RejectCounter,
        issued: Iterable[str] = (),
    ):
        self.learner = learner
        self.metrics = metrics
        self.acks = acks
        self.rejected = rejected
        self.queue: queue.SimpleQueue[LearnerEvent] = queue.SimpleQueue()
        self._lock = threading.Lock()  # the demo store, the ids issued and the watch
        self._closed = False
        self.issued: set[str] = set(issued)
        self.demonstrators = DemonstratorWatch(time.monotonic())
        self.subscriptions: list[Any] = []

    def subscribe(self, runtime: ServiceRuntime) -> None:
        """Declare every subscription whose messages this takes in."""
        session, keys = runtime.session, runtime.keys
        assert session is not None
        self.subscriptions = [
            # Before the demos: a request is known by the time its answer can come.
            runtime.subscribe(keys.demo_requests, DemoRequest, self.on_request),
            runtime.subscribe(keys.transitions, TransitionBatch, self.on_batch),
            runtime.subscribe(keys.episodes, EpisodeSummary, self.on_summary),
            runtime.subscribe(keys.demo_answer, Demo, self.on_demo),
            watch_alive(session, keys, self.on_actor, role="actor"),
            watch_alive(session, keys, self.on_demonstrator, role=DEMONSTRATOR),
        ]

    def close(self) -> None:
        """Stop taking demos (a sender keeps one not acked) and undeclare the subscriptions."""
        with self._lock:
            self._closed = True
        for subscription in self.subscriptions:
            subscription.undeclare()

    def events(self, wait: float) -> Iterator[LearnerEvent]:
        """Everything queued, in order, as it is taken; wait up to ``wait`` s for the first."""
        try:
            event = self.queue.get(timeout=wait) if wait > 0 else self.queue.get_nowait()
        except queue.Empty:
            return
        while True:
            yield event
            try:
                event = self.queue.get_nowait()
            except queue.Empty:
                return

    # ------------------------------------------------------------------ zenoh's threads

    def on_batch(self, batch: TransitionBatch) -> None:
        # Checks the codec cannot make: ids must make keys, episodes fit the task.
        try:
            check_chunk("actor id", batch.actor_id)
        except ValueError:
            self.rejected.reject(batch.KIND, "bad_actor_id", batch.actor_id[:40])
            return
        if len(batch.rewards) > self.learner.task.max_steps:
            self.rejected.reject(batch.KIND, "too_long", f"{len(batch.rewards)} steps")
            return
        self.queue.put(BatchArrived(batch))

    def on_summary(self, summary: EpisodeSummary) -> None:
        self.queue.put(EpisodeReported(summary, time.monotonic()))

    def on_actor(self, role: str, ident: str, alive: bool) -> None:
        self.queue.put(ActorLiveness(ident, alive))

    def on_demonstrator(self, role: str, ident: str, alive: bool) -> None:
        with self._lock:
            self.demonstrators.changed(ident, alive, time.monotonic())

    def on_request(self, request: DemoRequest) -> None:
        with self._lock:
            self.issued.add(request.query_id)

    def on_demo(self, demo: Demo) -> None:
        """Store, then ack (every copy: an ack can be lost), then queue it for learning.

        A demo longer than the task's episodes is refused (``stored=False``, so its sender
        stops resending) before anything is stored: the codec only bounds it by
        :data:`~services.messages.MAX_EPISODE_STEPS`, as it does not know the task. A
        copy of a stored demo is acked and counted as a ``duplicate`` rejection; a demo
        for a query id no request carried is counted as ``unknown_query`` and not acked
        (were its request only late, a resent copy is stored).
        """
        if len(demo.actions) > self.learner.task.max_steps:
            self.rejected.reject(demo.KIND, "too_long", f"{len(demo.actions)} steps")
            self.acks.send(DemoAck(query_id=demo.query_id, stored=False, duplicate=False))
            return
        trajectory = demo.trajectory
        with self._lock:
            if self._closed:
                return  # not stored, so not acked: the sender keeps it
            if self.learner.has_demo(demo.query_id):
                self.metrics.duplicates.inc()
                self.rejected.reject(demo.KIND, "duplicate", demo.query_id)
                self.acks.send(DemoAck(query_id=demo.query_id, stored=True, duplicate=True))
                return
            if demo.query_id not in self.issued:
                self.rejected.reject(demo.KIND, "unknown_query", demo.query_id[:40])
                return
            start = time.perf_counter()
            fresh = self.learner.store_demo(
                demo.query_id, trajectory, source=demo.worker_id, meta=dict(demo.meta)
            )
            self.metrics.store_seconds.observe(time.perf_counter() - start)
        self.acks.send(DemoAck(query_id=demo.query_id, stored=True, duplicate=not fresh))
        if fresh:
            log.info("demo %s from %s stored", demo.query_id, demo.worker_id)
            self.queue.put(DemoStored(trajectory))
        else:
            self.metrics.duplicates.inc()

    # ------------------------------------------------------------------ the demonstrators

    def demonstrators_alive(self) -> int:
        with self._lock:
            return len(self.demonstrators.alive)

    def demonstrators_absent(self, now: float) -> float:
        """Seconds since the last demonstrator went (0 while one is alive)."""
        with self._lock:
            return self.demonstrators.absent_for(now)

    def demonstrators_absent_total(self, now: float) -> float:
        """Seconds without any demonstrator since this learner started."""
        with self._lock:
            return self.demonstrators.absent_total(now)
