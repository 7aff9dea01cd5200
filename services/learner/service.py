"""The learner service: :class:`early.learner.Learner` fed by actors and demonstrators over zenoh.

It trains exactly as the inline loop does, one SAC update per env step (times
``utd``) once the agent buffer holds a batch, only on episodes that arrive as
:class:`TransitionBatch` es rather than one step at a time::

    summary = run_learner(ServiceOptions(run="run-42", connect=["tcp/127.0.0.1:7447"]),
                          TrainConfig(method="sac", steps=100_000), Path("runs/run-42"))

Threads. zenoh's callbacks only put events (:mod:`services.learner.events`) on a
queue; the replay buffer and SAC are touched by the main loop alone. Demos are the
exception: the callback stores a demo durably (SQLite) and acks it at once, so an
ack never waits for a long evaluation, and queues it for the main loop to learn from.

The main loop, in the order the inline loop does things: take the next episode,
train until the updates owed for it are done, then evaluate if an ``eval_every``
mark was passed; stop once ``config.steps`` env steps have arrived and been
trained on. With ``train_ahead`` the learner does not sit idle while an actor
takes the step it was just granted: it runs that step's update before the step
arrives, on the buffer without it, so the actor's next action still comes from
weights that count every update inline would have done. Between chunks of
updates it serves the bus: credit (see :mod:`services.learner.flow`), the policy
every ``publish_every`` updates, the critics once an episode's last batch is
trained on (its actor scores the episode with them) and status a few times a
second.

People. A demo from a teaching station carries the person's time in its meta, which
:meth:`Learner.store_demo` also writes to ``human_demos.csv``; the station's NASA-TLX
form arrives as a :class:`TaskLoad`, is written to ``task_load.csv`` and acked like a
demo. A completed run waits up to ``task_load_wait`` seconds for the forms of stations
whose session is still open (their ``alive/teacher/<id>`` tokens), so a person can
rate the session once training is over.
"""

from __future__ import annotations

import json
import logging
import math
import queue
import threading
import time
from collections import deque
from collections.abc import Callable
from dataclasses import dataclass
from pathlib import Path
from typing import Any

import numpy as np
import zenoh
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from early.checkpoint import CheckpointSchedule
from early.config import TrainConfig
from early.learner import Learner
from early.methods import METHODS, UPFRONT_METHODS
from early.run_dir import RunDirectory
from services.actor.episodes import batch_trajectory
from services.bus import check_chunk, publisher, subscribe, watch_alive
from services.learner.demonstrators import NO_DEMONSTRATOR_AFTER, DemonstratorWatch
from services.learner.events import (
    ActorLiveness,
    BatchArrived,
    DemoStored,
    EpisodeReported,
    LearnerEvent,
)
from services.learner.flow import (
    DEFAULT_PUBLISH_EVERY,
    DEFAULT_TRAIN_AHEAD,
    DEFAULT_WINDOW,
    FlowControl,
)
from services.learner.weights import PARTS, WeightsWire
from services.messages import (
    TLX_SCALES,
    Credit,
    Demo,
    DemoAck,
    DemoRequest,
    EpisodeSummary,
    LearnerStatus,
    TaskLoad,
    TransitionBatch,
)
from services.query_broker.broker import STATE_FILE as BROKER_STATE_FILE
from services.roles import DEMONSTRATOR, TEACHER
from services.service import ServiceOptions, ServiceRuntime

log = logging.getLogger(__name__)

STATUS_EVERY = 0.25  # seconds between status messages
CREDIT_EVERY = 0.5  # seconds between re-sends of every grant (they are cumulative)
WEIGHTS_RETRY_EVERY = 1.0  # seconds between re-sends of weights to actors that have none
TRAIN_SLICE = 0.05  # seconds of updates between two looks at the bus
IDLE_WAIT = 0.05  # seconds to wait for an event when there is nothing to train on


class LearnerMetrics:
    """The learner's Prometheus metrics, on the service's own registry."""

    def __init__(self, registry: CollectorRegistry):
        def gauge(name: str, doc: str) -> Gauge:
            return Gauge(name, doc, registry=registry)

        def counter(name: str, doc: str) -> Counter:
            return Counter(name, doc, registry=registry)

        self.env_steps = counter("early_learner_env_steps", "Env steps received and learned from")
        self.updates = counter("early_learner_updates", "SAC gradient updates")
        self.agent_size = gauge("early_learner_replay_agent_size", "Agent buffer transitions")
        self.demo_size = gauge("early_learner_replay_demo_size", "Demo buffer transitions")
        self.demos = counter("early_learner_demos", "Demos in the replay (stored, then learned)")
        self.duplicates = counter(
            "early_learner_demos_duplicate", "Demos received again under a stored query id"
        )
        self.store_seconds = Histogram(
            "early_learner_demo_store_seconds",
            "Time to store a demo durably before acking it",
            buckets=(0.001, 0.003, 0.01, 0.03, 0.1, 0.3, 1.0, 3.0),
            registry=registry,
        )
        self.weight_version = gauge("early_learner_weight_version", "Last published weights")
        self.success_rate = gauge("early_learner_success_rate", "Last evaluation's success rate")
        self.backlog = gauge("early_learner_update_backlog", "Updates owed for data received")
        self.lost = counter(
            "early_learner_transition_batches_lost", "Transition batches missing from seq gaps"
        )
        self.consumed = gauge(
            "early_learner_consumed_steps",
            "Env steps received and trained on (what credit follows)",
        )
        self.actors = gauge("early_learner_actors", "Live actors")
        self.success_rate.set(math.nan)


@dataclass
class Arrival:
    """A batch that has arrived and waits to be learned from."""

    batch: TransitionBatch
    count: int  # the actor's env steps at it, as flow control counts them


class LearnerService:
    """One run's learner: the bus around an :class:`early.learner.Learner`."""

    def __init__(
        self,
        runtime: ServiceRuntime,
        learner: Learner,
        utd: float,
        publish_every: int,
        window: int,
        task_load_wait: float = 0.0,
        train_ahead: int = DEFAULT_TRAIN_AHEAD,
        incarnation: int = 0,
        issued: set[str] | None = None,
    ):
        self.runtime = runtime
        self.task_load_wait = task_load_wait
        self.teachers: set[str] = set()  # stations whose session is open (no form yet)
        self.forms: set[str] = set()  # ids of the NASA-TLX forms stored
        self.learner = learner
        self.config = learner.config
        self.utd = utd
        self.publish_every = publish_every
        self.train_ahead = train_ahead
        self.metrics = LearnerMetrics(runtime.registry)
        self.metrics.demos.inc(learner.demos_used)  # reloaded from the demo store
        # A resumed learner grants only the steps the run still lacks.
        self.flow = FlowControl(self.config.steps - learner.env_steps, window)
        self.events: queue.SimpleQueue[LearnerEvent] = queue.SimpleQueue()
        self.arrived: deque[Arrival] = deque()
        self.current: Arrival | None = None  # the batch being trained on
        self.skipped = 0  # updates owed that could not run (no batch in the buffer)
        self.episode_returns: dict[str, float] = {}  # each actor's episode so far, for TensorBoard
        if learner.resumed is not None:
            self.skipped = learner.resumed["skipped"]
        self.schedule = CheckpointSchedule(self.config.checkpoint_every, learner.env_steps)
        self.checkpointed: tuple[int, int] | None = None  # (env step, updates) of the last
        # Actors take only a newer version than theirs: each start of the learner
        # numbers its weights above every version an earlier one published.
        self.version = incarnation * VERSION_STRIDE - 1
        self.weights: zenoh.ZBytes | None = None  # the last version published, for re-sends
        self.wires: dict[tuple[str, ...], WeightsWire] = {}  # by the parts they carry
        self.published_at_update = 0
        self.sent_grants: dict[str, tuple[int, int, int]] = {}  # the last Credit's numbers
        # Per actor, the version of the critics sent for its last episode trained on.
        self.scoring_critics: dict[str, int] = {}
        self._next_status = self._next_credit = self._next_weights_retry = 0.0
        self._demo_lock = threading.Lock()
        self._closed = False
        # The query ids the broker asked demos for: a demo answers one of them or none.
        self.issued: set[str] = set(issued or ())
        self.demonstrators = DemonstratorWatch(time.monotonic())
        self._absence_said = False  # the log says once per gap that no demo can come
        self._wants_demos = METHODS[self.config.method].rule is not None or (
            self.config.method in UPFRONT_METHODS
        )

        session, keys = runtime.session, runtime.keys
        assert session is not None
        seal = runtime.options.seal
        self.weights_out = publisher(session, keys.weights, reliable=True, seal=seal)
        self.status_out = publisher(session, keys.status, reliable=True, seal=seal)
        self.acks_out = publisher(session, keys.demo_ack, reliable=True, seal=seal)
        self.task_load_acks = publisher(session, keys.task_load_ack, reliable=True, seal=seal)
        self.credit_out: dict[str, Any] = {}
        rejected = runtime.rejected
        self.subscriptions = [
            # Before the demos: a request is known by the time its answer can come.
            subscribe(
                session, keys.demo_requests, DemoRequest, self._on_request, rejected, seal=seal
            ),
            subscribe(session, keys.transitions, TransitionBatch, self._on_batch, rejected),
            subscribe(session, keys.episodes, EpisodeSummary, self._on_summary, rejected),
            subscribe(session, keys.demo_answer, Demo, self._on_demo, rejected),
            watch_alive(session, keys, self._on_alive, role="actor"),
            watch_alive(session, keys, self._on_demonstrator, role=DEMONSTRATOR),
        ]
        # Kept past finish(): a person rates the session once the run is over.
        self.teaching = [
            subscribe(session, keys.task_load, TaskLoad, self._on_task_load, rejected),
            watch_alive(session, keys, self._on_teacher, role=TEACHER),
        ]

    # ------------------------------------------------------------------ zenoh's threads

    def _on_batch(self, batch: TransitionBatch) -> None:
        # Checks the codec cannot make: ids must make keys, episodes fit the task.
        try:
            check_chunk("actor id", batch.actor_id)
        except ValueError:
            self.runtime.rejected.reject(batch.KIND, "bad_actor_id", batch.actor_id[:40])
            return
        if len(batch.rewards) > self.learner.task.max_steps:
            self.runtime.rejected.reject(batch.KIND, "too_long", f"{len(batch.rewards)} steps")
            return
        self.events.put(BatchArrived(batch))

    def _on_summary(self, summary: EpisodeSummary) -> None:
        self.events.put(EpisodeReported(summary, time.monotonic()))

    def _on_alive(self, role: str, ident: str, alive: bool) -> None:
        self.events.put(ActorLiveness(ident, alive))

    def _on_demonstrator(self, role: str, ident: str, alive: bool) -> None:
        with self._demo_lock:
            self.demonstrators.changed(ident, alive, time.monotonic())

    def demonstrators_absent(self, now: float) -> float:
        """Seconds without a demonstrator while demos are owed (0 if one is alive or none
        is owed)."""
        if not self._wants_demos or self.learner.demos_used >= self.config.demo_budget:
            return 0.0
        with self._demo_lock:
            return self.demonstrators.absent_for(now)

    def _on_request(self, request: DemoRequest) -> None:
        with self._demo_lock:
            self.issued.add(request.query_id)

    def _on_demo(self, demo: Demo) -> None:
        """Store, then ack (every copy: an ack can be lost), then queue it for learning.

        A demo longer than the task's episodes is refused (``stored=False``, so its sender
        stops resending) before anything is stored: the codec only bounds it by
        :data:`~services.messages.MAX_EPISODE_STEPS`, as it does not know the task. A
        copy of a stored demo is acked and counted as a ``duplicate`` rejection; a demo
        for a query id no request carried is counted as ``unknown_query`` and not acked
        (were its request only late, a resent copy is stored).
        """
        rejected = self.runtime.rejected
        if len(demo.actions) > self.learner.task.max_steps:
            rejected.reject(demo.KIND, "too_long", f"{len(demo.actions)} steps")
            self.acks_out.send(DemoAck(query_id=demo.query_id, stored=False, duplicate=False))
            return
        trajectory = demo.trajectory
        with self._demo_lock:
            if self._closed:
                return  # not stored, so not acked: the sender keeps it
            if self.learner.has_demo(demo.query_id):
                self.metrics.duplicates.inc()
                rejected.reject(demo.KIND, "duplicate", demo.query_id)
                self.acks_out.send(DemoAck(query_id=demo.query_id, stored=True, duplicate=True))
                return
            if demo.query_id not in self.issued:
                rejected.reject(demo.KIND, "unknown_query", demo.query_id[:40])
                return
            start = time.perf_counter()
            fresh = self.learner.store_demo(
                demo.query_id, trajectory, source=demo.worker_id, meta=dict(demo.meta)
            )
            self.metrics.store_seconds.observe(time.perf_counter() - start)
        self.acks_out.send(DemoAck(query_id=demo.query_id, stored=True, duplicate=not fresh))
        if fresh:
            log.info("demo %s from %s stored", demo.query_id, demo.worker_id)
            self.events.put(DemoStored(trajectory))
        else:
            self.metrics.duplicates.inc()

    def _on_teacher(self, role: str, ident: str, alive: bool) -> None:
        with self._demo_lock:
            if alive:
                self.teachers.add(ident)
            else:
                self.teachers.discard(ident)

    def _on_task_load(self, form: TaskLoad) -> None:
        """Write the form once (by its id), then ack every copy."""
        with self._demo_lock:
            if form.query_id not in self.forms:
                self.forms.add(form.query_id)
                row = {"station_id": form.station_id, "session_seconds": form.session_seconds}
                row["demos"] = form.demos
                for scale in TLX_SCALES:
                    row[scale] = getattr(form, scale)
                self.learner.add_task_load(row)
                log.info("NASA-TLX form %s from %s stored", form.query_id, form.station_id)
            self.teachers.discard(form.station_id)
        self.task_load_acks.send(DemoAck(query_id=form.query_id, stored=True, duplicate=False))

    def wait_for_task_loads(self) -> None:
        """Wait up to ``task_load_wait`` seconds while teaching sessions are still open."""
        deadline = time.monotonic() + self.task_load_wait
        logged = False
        while time.monotonic() < deadline and not self.runtime.stopping.is_set():
            with self._demo_lock:
                open_sessions = sorted(self.teachers)
            if not open_sessions:
                return
            if not logged:
                log.info(
                    "training done; waiting up to %.0f s for the NASA-TLX forms of %s",
                    self.task_load_wait,
                    ", ".join(open_sessions),
                )
                logged = True
            if time.monotonic() >= self._next_status:
                self.publish_status()  # stations show the form once the steps are done
            time.sleep(0.1)

    # ------------------------------------------------------------------ the main loop

    def run(self) -> dict[str, Any]:
        self.publish_weights()  # version 0: actors start with it
        status = "completed"
        while True:
            if self.runtime.stopping.is_set():
                status = "interrupted"
                break
            self.handle_events(wait=0.0)
            if self.owed() > 0:
                self.serve_bus()
                self.train(TRAIN_SLICE)
                continue
            # The batch's updates are done: the credit they earn goes out now, before
            # any wait below (an actor held to a small window waits for exactly this).
            self.finish_batch()
            self.serve_bus()
            if self.learner.maybe_evaluate() is not None:
                self.on_evaluated()
            if self.schedule.due(self.learner.env_steps):
                self.save_checkpoint()
            if self.learner.env_steps >= self.config.steps:
                break
            if self.arrived:
                self.learn_from(self.arrived.popleft())
            elif self.owed_ahead() > 0:
                self.train(TRAIN_SLICE, self.owed_ahead)
            else:
                self.handle_events(wait=IDLE_WAIT)
        return self.finish(status)

    def save_checkpoint(self) -> None:
        """The learner's state into ``checkpoint.pt``: between updates, so it is whole
        (batches queued and not yet learned are not in it; their actors' steps are lost)."""
        seconds = self.learner.save_checkpoint({"skipped": self.skipped})
        self.schedule.taken(self.learner.env_steps)
        self.checkpointed = (self.learner.env_steps, self.learner.sac.updates)
        log.info("checkpoint at env step %d in %.3f s", self.learner.env_steps, seconds)

    def handle_events(self, wait: float) -> None:
        """Everything the callbacks queued; wait up to ``wait`` seconds for the first."""
        try:
            event = self.events.get(timeout=wait) if wait > 0 else self.events.get_nowait()
        except queue.Empty:
            return
        while True:
            self.handle(event)
            try:
                event = self.events.get_nowait()
            except queue.Empty:
                return

    def handle(self, event: LearnerEvent) -> None:
        match event:
            case BatchArrived(batch):
                self._handle_batch(batch)
            case EpisodeReported(summary, at):
                self._handle_report(summary, at)
            case DemoStored(trajectory):
                self.learner.learn_demo(trajectory)
                self.metrics.demos.inc()
            case ActorLiveness(ident, alive):
                self._handle_liveness(ident, alive)

    def _handle_batch(self, batch: TransitionBatch) -> None:
        lost = self.flow.lost_batches
        count = self.flow.arrived(batch.actor_id, batch.seq, batch.env_steps, len(batch.rewards))
        self.metrics.lost.inc(self.flow.lost_batches - lost)
        if count is not None:  # None: a copy resent by a waiting actor
            self.arrived.append(Arrival(batch, count))

    def _handle_report(self, summary: EpisodeSummary, at: float) -> None:
        lost = self.flow.lost_batches
        # Senders that do not say which batch ended the episode sent it as one.
        last = summary.last_batch if summary.last_batch >= 0 else summary.episode
        self.flow.reported(summary.actor_id, last, summary.env_steps, at)
        self.metrics.lost.inc(self.flow.lost_batches - lost)

    def _handle_liveness(self, ident: str, alive: bool) -> None:
        if alive:
            if self.flow.join(ident):
                log.info("actor %s joined", ident)
                self._next_weights_retry = 0.0  # it needs weights now
        else:
            log.info("actor %s left", ident)
            self.flow.leave(ident)
            self.sent_grants.pop(ident, None)
            self.scoring_critics.pop(ident, None)
            publisher_ = self.credit_out.pop(ident, None)
            if publisher_ is not None:
                publisher_.close()

    def learn_from(self, arrival: Arrival) -> None:
        """The batch into the agent buffer: its steps count, its updates become owed."""
        batch = arrival.batch
        ended = np.zeros(len(batch.rewards), dtype=bool)
        ended[-1] = batch.episode_end
        self.learner.add_transitions(
            batch.obs,
            batch.actions,
            batch.rewards,
            batch.next_obs,
            batch.terminated,
            ended,
            stream=batch.actor_id,  # n-step returns chain each actor's steps apart
        )
        so_far = self.episode_returns.get(batch.actor_id, 0.0) + float(np.sum(batch.rewards))
        self.episode_returns[batch.actor_id] = so_far
        if batch.episode_end:
            self.learner.end_episode(batch_trajectory(batch).success)
            self.learner.record_episode(self.episode_returns.pop(batch.actor_id))
        self.metrics.env_steps.inc(len(batch.rewards))
        self.current = arrival

    def finish_batch(self) -> None:
        """The current batch's updates are done: it counts as consumed, and if it ended an
        episode its actor gets the critics to score that episode with (before the credit
        that says so, which :meth:`serve_bus` sends next)."""
        if self.current is not None:
            actor_id = self.current.batch.actor_id
            self.flow.consumed(actor_id, self.current.count)
            if self.current.batch.episode_end:
                self.scoring_critics[actor_id] = self.publish_critics()
            self.current = None

    def target_updates(self, env_steps: int) -> int:
        """The updates the inline loop would have done after ``env_steps`` steps, times ``utd``.

        Inline: one per step from the step at which the buffer first holds a batch.
        """
        eligible = max(0, env_steps - self.config.sac.batch_size + 1)
        return math.floor(self.utd * eligible + 1e-9)

    def updates_done(self) -> int:
        """Updates run, and those owed that could not run (skipped)."""
        return self.learner.sac.updates + self.skipped

    def owed(self) -> int:
        return self.target_updates(self.learner.env_steps) - self.updates_done()

    def owed_ahead(self) -> int:
        """Updates the learner may run before their steps arrive (``train_ahead``).

        Only for steps an actor has been granted and not yet sent, so every update
        ahead is one the run will owe; and only once the buffer holds a batch, so none
        is skipped that inline would have done.
        """
        if self.train_ahead == 0 or self.arrived or self.current is not None:
            return 0
        if not self.learner.replay.ready(self.config.sac.batch_size):
            return 0
        ahead = min(self.train_ahead, self.flow.outstanding)
        steps = min(self.learner.env_steps + ahead, self.config.steps)
        return self.target_updates(steps) - self.updates_done()

    def train(self, seconds: float, owed: Callable[[], int] | None = None) -> None:
        """Updates ``owed`` (default: for the steps received), for at most ``seconds``;
        publish weights on every ``publish_every``."""
        owed = owed or self.owed
        deadline = time.perf_counter() + seconds
        before = self.learner.sac.updates
        while owed() > 0:
            if self.learner.update() is None:
                self.skipped += 1  # a buffer smaller than a batch: owed, but impossible
            if self.learner.sac.updates - self.published_at_update >= self.publish_every:
                self.publish_weights(("actor",))  # the critics go out at episode ends
            if time.perf_counter() > deadline:
                break
        self.metrics.updates.inc(self.learner.sac.updates - before)

    # ------------------------------------------------------------------ the bus

    def backlog_steps(self) -> int:
        """Env steps received and not yet trained on (queued, or in the current batch)."""
        queued = sum(len(a.batch.rewards) for a in self.arrived)
        current = len(self.current.batch.rewards) if self.current is not None else 0
        return queued + current

    def serve_bus(self) -> None:
        now = time.monotonic()
        queued = sum(len(a.batch.rewards) for a in self.arrived)
        self.metrics.backlog.set(max(0, self.owed()) + math.floor(self.utd * queued))
        current = len(self.current.batch.rewards) if self.current is not None else 0
        self.metrics.consumed.set(self.learner.env_steps - current)
        self.metrics.agent_size.set(len(self.learner.replay.agent))
        self.metrics.demo_size.set(len(self.learner.replay.demo))
        self.metrics.actors.set(len(self.flow.accounts))
        self.send_credit(now)
        if now >= self._next_weights_retry:
            self._next_weights_retry = now + WEIGHTS_RETRY_EVERY
            # An actor that has sent nothing may have missed every weights message.
            if any(a.last_seq < 0 for a in self.flow.accounts.values()):
                self.publish_weights(republish=True)
        if now >= self._next_status:
            self.publish_status()

    def send_credit(self, now: float) -> None:
        hold = self.config.method in UPFRONT_METHODS and (
            self.learner.demos_used < self.config.demo_budget
        )
        grants = self.flow.grants(self.backlog_steps(), now, hold=hold)
        resend = now >= self._next_credit
        if resend:
            self._next_credit = now + CREDIT_EVERY
        for actor_id, grant in grants.items():
            consumed = self.flow.accounts[actor_id].consumed
            critics = self.scoring_critics.get(actor_id, -1)
            if resend or self.sent_grants.get(actor_id) != (grant, consumed, critics):
                self.sent_grants[actor_id] = (grant, consumed, critics)
                self.credit(actor_id).send(
                    Credit(
                        actor_id=actor_id,
                        grant=grant,
                        env_step=self.learner.env_steps,
                        consumed=consumed,
                        critics=critics,
                    )
                )

    def credit(self, actor_id: str) -> Any:
        if actor_id not in self.credit_out:
            session = self.runtime.session
            assert session is not None
            self.credit_out[actor_id] = publisher(
                session, self.runtime.keys.credit(actor_id), reliable=True
            )
        return self.credit_out[actor_id]

    def publish_weights(self, parts: tuple[str, ...] = PARTS, republish: bool = False) -> None:
        """The current weights' ``parts`` as the next version, or (``republish``) the last
        version again, with whichever parts it had."""
        if not republish or self.weights is None:
            self.version += 1
            self.published_at_update = self.learner.sac.updates
            # As ZBytes: zenoh copies the buffer once, and a re-send copies nothing.
            self.weights = zenoh.ZBytes(self.wire(parts).payload(self.version))
            self.metrics.weight_version.set(self.version)
        self.weights_out.put(self.weights)

    def wire(self, parts: tuple[str, ...]) -> WeightsWire:
        """The writer of ``Weights`` messages carrying ``parts``, made on first use."""
        if parts not in self.wires:
            self.wires[parts] = WeightsWire(self.learner.sac, parts)
        return self.wires[parts]

    def publish_critics(self) -> int:
        """The critics as they are now, for scoring an episode just trained on; their version.

        After every update only the policy goes out (a third of the bytes); the
        critics are only needed to score finished episodes. They belong to the last
        version published, or, if updates came since it, go out with the policy as
        a new version. So a version names one set of critics.
        """
        if self.learner.sac.updates > self.published_at_update:
            self.publish_weights()
        else:
            self.weights_out.put(self.wire(("critic",)).payload(self.version))
        return self.version

    def publish_status(self, done: bool = False) -> None:
        now = time.monotonic()
        self._next_status = now + STATUS_EVERY
        learner = self.learner
        absent = self.demonstrators_absent(now)
        if absent >= NO_DEMONSTRATOR_AFTER and not self._absence_said:
            log.warning(
                "no demonstrator alive for %.0f s: %d of %d demos cannot come until one is",
                absent,
                self.config.demo_budget - learner.demos_used,
                self.config.demo_budget,
            )
        self._absence_said = absent >= NO_DEMONSTRATOR_AFTER
        with self._demo_lock:
            alive = len(self.demonstrators.alive)
        rate = learner.last_success_rate
        elapsed = time.perf_counter() - learner.started
        self.status_out.send(
            LearnerStatus(
                env_step=learner.env_steps,
                total_steps=self.config.steps,
                updates=learner.sac.updates,
                success_rate=-1.0 if rate is None else rate,
                demos_used=learner.demos_used,
                demo_budget=self.config.demo_budget,
                steps_per_second=learner.env_steps / max(elapsed, 1e-9),
                done=done,
                demonstrators=alive,
                no_demonstrator=absent,
            )
        )

    def on_evaluated(self) -> None:
        rate = self.learner.last_success_rate
        log.info(
            "env step %d: success rate %.3f, %d updates, %d demos",
            self.learner.env_steps,
            rate,
            self.learner.sac.updates,
            self.learner.demos_used,
        )
        self.metrics.success_rate.set(math.nan if rate is None else rate)
        self.publish_status()

    def finish(self, status: str) -> dict[str, Any]:
        """Stop taking demos, write the run's files, then tell everyone: final weights, done."""
        with self._demo_lock:
            self._closed = True
        for subscription in self.subscriptions:
            subscription.undeclare()
        if self.checkpointed != (self.learner.env_steps, self.learner.sac.updates):
            self.save_checkpoint()
        with self._demo_lock:
            absent = self.demonstrators.absent_total(time.monotonic())
        # A run that ends short of its demos says whether it had anyone to ask.
        summary = self.learner.finish(status, {"no_demonstrator_seconds": round(absent, 1)})
        if status == "completed" and self.task_load_wait > 0:
            self.wait_for_task_loads()
        for subscription in self.teaching:
            subscription.undeclare()
        self.publish_weights()
        self.publish_status(done=True)
        log.info(
            "run %s: %d env steps, %d updates, final success rate %s; "
            "%d transition batches lost, %d resent copies dropped",
            status,
            summary["env_steps"],
            summary["updates"],
            summary["final_success_rate"],
            self.flow.lost_batches,
            self.flow.duplicates,
        )
        return summary


INCARNATION_FILE = "learner.json"  # in the run directory: how often its learner started
# Versions of one start of the learner: start k numbers its weights from k * VERSION_STRIDE,
# which keeps 2**21 starts of 2**32 versions each within the messages' counter bound.
VERSION_STRIDE = 2**32


def issued_queries(run_dir: Path) -> set[str]:
    """The query ids of the broker's snapshot in ``run_dir`` (an embedded run shares it),
    so a restarted learner knows the queries asked before it started."""
    path = Path(run_dir) / BROKER_STATE_FILE
    try:
        state = json.loads(path.read_text())
    except (OSError, ValueError):
        return set()
    entries = [*state.get("pending", []), *state.get("answered", [])]
    return {str(entry["query_id"]) for entry in entries if "query_id" in entry}


def next_incarnation(run_dir: Path) -> int:
    """This start of the run's learner: 0 the first time, one more at each restart."""
    path = Path(run_dir) / INCARNATION_FILE
    starts = json.loads(path.read_text())["starts"] if path.is_file() else 0
    Path(run_dir).mkdir(parents=True, exist_ok=True)
    tmp = path.with_name(path.name + ".tmp")
    tmp.write_text(json.dumps({"starts": starts + 1}) + "\n")
    tmp.replace(path)
    return starts


def check_learner_options(
    utd: float, publish_every: int, window: int, train_ahead: int = 0
) -> None:
    """``ValueError`` unless the learner's options can work."""
    if utd <= 0:
        raise ValueError(f"utd must be positive, got {utd}")
    if publish_every < 1:
        raise ValueError(f"publish_every must be at least 1, got {publish_every}")
    if window < 1:
        raise ValueError(f"window must be at least one env step, got {window}")
    if train_ahead < 0:
        raise ValueError(f"train_ahead must be 0 or more updates, got {train_ahead}")


def run_learner(
    options: ServiceOptions,
    config: TrainConfig,
    run_dir: Path,
    *,
    utd: float = 1.0,
    publish_every: int = DEFAULT_PUBLISH_EVERY,
    window: int = DEFAULT_WINDOW,
    task_load_wait: float = 0.0,
    train_ahead: int = DEFAULT_TRAIN_AHEAD,
    resume: bool = False,
) -> dict[str, Any]:
    """Serve one run's learner until ``config.steps`` env steps are learned from; the summary.

    ``utd`` is updates per env step; ``publish_every`` is updates between weights;
    ``window`` is how many env steps an actor may run ahead of what was trained on;
    ``train_ahead`` is how many updates the learner may run for steps granted and
    not yet arrived; ``resume`` goes on from the run directory's ``checkpoint.pt``
    (from the first step, with every stored demo, if there is none yet).
    """
    check_learner_options(utd, publish_every, window, train_ahead)
    incarnation = next_incarnation(run_dir)
    with ServiceRuntime(options, role="learner", ident="0") as runtime:
        learner = Learner(config, RunDirectory(run_dir), mode="distributed", resume=resume)
        service = LearnerService(
            runtime,
            learner,
            utd,
            publish_every,
            window,
            task_load_wait,
            train_ahead,
            incarnation=incarnation,
            issued=issued_queries(run_dir),
        )
        if resume:
            log.info(
                "learner start %d resumes at env step %d, %d updates, %d demos",
                incarnation,
                learner.env_steps,
                learner.sac.updates,
                learner.demos_used,
            )
        log.info(
            "learner of run %s: %d steps, utd %g, window %d, train ahead %d, metrics at %s",
            options.run,
            config.steps,
            utd,
            window,
            train_ahead,
            runtime.metrics_url,
        )
        return service.run()
