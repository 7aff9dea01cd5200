"""The query broker service: the EARLY rule over the bus, with demos asked of live demonstrators.

It owns the run's one :class:`~early.query.EarlyQuery` (the shifting history, in the
arrival order of episode summaries) and a :class:`Dispatcher` (the queries in flight).
Zenoh threads only put events (:mod:`services.query_broker.events`) on a queue; one loop
applies them in order, so the rule and the table need no locks::

    run_broker(ServiceOptions(run="run-42", connect=["tcp/127.0.0.1:7447"]),
               TrainConfig(task="nav-1", method="early", demo_budget=60),
               run_dir=Path("runs/run-42"), request_timeout=30.0)   # until SIGTERM

Bus: summaries on ``keys.episodes``; requests out on ``keys.demo_request(worker)``; the
demos themselves on ``keys.demo_answer`` (only to learn their length and maker for
``queries.csv``) and the learner's acks on ``keys.demo_ack``; demonstrators, planners or
people, from their ``alive/demonstrator/<kind>/<id>`` tokens; the learner's env step from
``keys.status``; requests given back unanswered on ``keys.demo_return`` (re-sent at once).
It publishes the rule's history and the budget as a :class:`BrokerStatus` on
``keys.broker_status`` about once a second, for teaching stations to draw.

Files, in the run directory: ``queries.csv`` (a row per answered query) and
``broker_state.json`` (the rule's history, pending and answered ids). The snapshot is
written before a new query's request leaves, and read back on start: a restarted broker
reissues its pending queries under their ids and never reuses an id or respends budget.
"""

from __future__ import annotations

import logging
import math
import queue
import time
from collections.abc import Callable
from dataclasses import asdict
from pathlib import Path
from typing import Any, assert_never

import numpy as np
from prometheus_client import CollectorRegistry, Counter, Gauge, Histogram

from early.config import TrainConfig
from early.envs import OBS_DIM, load_task
from early.envs.dynamics import invalid_start_reason
from early.events import EventLog
from early.methods import UPFRONT_METHODS, make_query_rule, upfront_demo_starts, validate
from early.query import EarlyQuery, query_id
from early.run_dir import BROKER_STATE_FILE as STATE_FILE
from early.run_dir import QueryRow, RunDirectory
from services.bus import Publisher, watch_demonstrators
from services.messages import (
    DIMENSIONS,
    BrokerStatus,
    Demo,
    DemoAck,
    DemoRequest,
    DemoReturn,
    EpisodeSummary,
    LearnerStatus,
)
from services.query_broker.dispatcher import Answered, Dispatcher, Send
from services.query_broker.events import (
    AckArrived,
    BrokerEvent,
    DemonstratorLiveness,
    DemoSeen,
    EpisodeArrived,
    LearnerProgress,
    RequestReturned,
)
from services.roles import DemonstratorKind
from services.service import ServiceOptions, ServiceRuntime

log = logging.getLogger(__name__)

STATUS_EVERY = 1.0  # seconds between BrokerStatus messages
LATENCY_BUCKETS = (0.05, 0.1, 0.25, 0.5, 1, 2.5, 5, 10, 30, 60, 120, 300, 600, 1800)


class BrokerMetrics:
    """The broker's Prometheus metrics, on the service's own registry."""

    def __init__(self, registry: CollectorRegistry):
        self.episodes = Counter(
            "early_broker_episodes", "Episode summaries received", registry=registry
        )
        self.issued = Counter(
            "early_queries_issued", "Demo queries made (resends not counted)", registry=registry
        )
        self.answered = Counter(
            "early_queries_answered", "Queries answered by a stored demo", registry=registry
        )
        self.resends = Counter(
            "early_query_resends",
            "Requests sent again under the same query id, by why",
            ["reason"],
            registry=registry,
        )
        self.acks = Counter(
            "early_broker_acks",
            "Demo acks heard, by what they did (answered, duplicate, unknown, refused)",
            ["outcome"],
            registry=registry,
        )
        self.remaining = Gauge(
            "early_demo_budget_remaining",
            "Demos that may still be asked for (budget less pending and answered)",
            registry=registry,
        )
        self.pending = Gauge("early_queries_pending", "Queries not answered yet", registry=registry)
        self.queued = Gauge(
            "early_queries_queued",
            "Pending queries waiting for a free demonstrator",
            registry=registry,
        )
        self.alive = Gauge(
            "early_demonstrators_alive", "Demonstrators with a liveliness token", registry=registry
        )
        self.latency = Histogram(
            "early_demo_latency_seconds",
            "Seconds from a query to the learner's ack of its demo",
            buckets=LATENCY_BUCKETS,
            registry=registry,
        )
        self.threshold = Gauge(
            "early_uncertainty_threshold",
            "The query rule's current uncertainty threshold",
            registry=registry,
        )
        self.returns = Counter(
            "early_broker_returns",
            "Requests given back unanswered by a demonstrator, by whether it held them",
            ["outcome"],
            registry=registry,
        )
        for reason in ("timeout", "worker_lost", "restart", "returned"):  # zeros before the first
            self.resends.labels(reason)


class Broker:
    """The service's state and its event loop; :func:`run_broker` is how to run one."""

    def __init__(
        self,
        runtime: ServiceRuntime,
        config: TrainConfig,
        run_dir: Path,
        request_timeout: float,
        record_grace: float = 5.0,
        clock: Callable[[], float] = time.monotonic,
        human_timeout: float | None = None,
        fallback_after: float | None = None,
    ):
        validate(config)
        self.runtime = runtime
        self.config = config
        self.clock = clock
        self.task = load_task(config.task)
        self.rule: EarlyQuery | None = make_query_rule(config, self.task)
        asks = self.rule is not None or config.method in UPFRONT_METHODS
        budget = config.demo_budget if asks else 0
        self.dispatcher = Dispatcher(
            budget, request_timeout, record_grace, human_timeout, fallback_after
        )
        self.run = RunDirectory(run_dir)
        # The rule's view of each episode, beside the learner's curves in TensorBoard.
        self.tensorboard = EventLog(self.run.path) if self.rule is not None else None
        self.metrics = BrokerMetrics(runtime.registry)
        self.events: queue.SimpleQueue[BrokerEvent] = queue.SimpleQueue()
        self.episodes = 0
        self.learner_step: int | None = None
        self._requests: dict[str, Publisher] = {}
        self._subscriptions: list[Any] = []
        self._dirty = False
        self._saved_at = -1e9
        self._status_at = -1e9
        self._status_out: Publisher | None = None
        self.restored = self._restore()

    # ----------------------------------------------------------------- wiring

    def start(self) -> None:
        """Declare the subscriptions; from here on, events queue up for :meth:`serve`."""
        runtime, keys = self.runtime, self.runtime.keys
        assert runtime.session is not None

        def enqueue(event: Callable[[Any], BrokerEvent]) -> Callable[[Any], None]:
            return lambda msg: self.events.put(event(msg))

        self._subscriptions = [
            runtime.subscribe(keys.episodes, EpisodeSummary, enqueue(EpisodeArrived)),
            runtime.subscribe(keys.demo_answer, Demo, enqueue(DemoSeen)),
            runtime.subscribe(keys.demo_ack, DemoAck, enqueue(AckArrived)),
            runtime.subscribe(keys.status, LearnerStatus, enqueue(LearnerProgress)),
            runtime.subscribe(keys.demo_return, DemoReturn, enqueue(RequestReturned)),
            watch_demonstrators(
                runtime.session,
                keys,
                lambda kind, ident, alive: self.events.put(
                    DemonstratorLiveness(ident, kind, alive)
                ),
            ),
        ]
        self._status_out = runtime.publisher(keys.broker_status, reliable=True)

    def serve(self, tick: float = 0.1) -> None:
        """Apply events in order until the runtime stops; check timeouts every ``tick``."""
        if not self.restored:
            for i, feature in enumerate(upfront_demo_starts(self.config, self.task)):
                self._issue(query_id("u", i), feature, {"env_step": 0})
        self._save(force=True)  # the file appears once we listen: a sign of readiness
        while not self.runtime.stopping.is_set():
            try:
                event = self.events.get(timeout=tick)
            except queue.Empty:
                pass
            else:
                try:
                    self.handle(event)
                except Exception:  # counted and logged like a bad message; the broker goes on
                    self.runtime.rejected.reject(event.LABEL, "handler_error", exc_info=True)
            now = self.clock()
            self._publish(self.dispatcher.on_tick(now))
            for record in self.dispatcher.pop_records(now):
                self._write_row(record)
            self._update_gauges()
            self._publish_status(now)
            self._save()
        for record in self.dispatcher.pop_records(math.inf):  # answered, demo not seen yet
            self._write_row(record)
        self._save(force=True)

    def close(self) -> None:
        for sub in self._subscriptions:
            sub.undeclare()
        for pub in self._requests.values():
            pub.close()
        if self._status_out is not None:
            self._status_out.close()
        self.run.close()
        if self.tensorboard is not None:
            self.tensorboard.close()

    # ----------------------------------------------------------------- events

    def handle(self, event: BrokerEvent) -> None:
        now = self.clock()
        match event:
            case EpisodeArrived(summary):
                self._on_episode(summary)
            case AckArrived(ack):
                self._on_ack(ack, now)
            case DemoSeen(demo):
                self.dispatcher.on_demo(demo.query_id, demo.worker_id, len(demo.actions), demo.meta)
            case DemonstratorLiveness(worker_id, kind, alive):
                self._on_liveness(worker_id, kind, alive, now)
            case LearnerProgress(status):
                self.learner_step = status.env_step
            case RequestReturned(returned):
                self._on_return(returned, now)
            case _:
                assert_never(event)

    def _on_liveness(self, worker_id: str, kind: DemonstratorKind, alive: bool, now: float) -> None:
        if alive:
            log.info("demonstrator %s (%s) is up", worker_id, kind)
            sends = self.dispatcher.on_worker_up(worker_id, now, kind)
        else:
            log.warning(
                "demonstrator %s is gone (it held %s)",
                worker_id,
                self.dispatcher.busy_with(worker_id) or "nothing",
            )
            sends = self.dispatcher.on_worker_down(worker_id, now)
            gone = self._requests.pop(worker_id, None)
            if gone is not None:  # worker ids may be per process: do not collect them
                gone.close()
        self._save(force=True)
        self._publish(sends)

    def _on_episode(self, msg: EpisodeSummary) -> None:
        self.episodes += 1
        self.metrics.episodes.inc()
        if self.rule is None:
            return
        reason = invalid_start_reason(self.task, msg.phi)
        if reason is not None:  # a demonstrator could never answer it: keep it out of H
            detail = f"{msg.actor_id}: {reason}"
            self.runtime.rejected.reject(
                "episode", "bad_feature", detail, self.runtime.keys.episodes
            )
            return
        step = self.learner_step if self.learner_step is not None else msg.env_steps
        may_ask = self.config.may_ask_after(step, self.rule.used)
        decision = self.rule.decide(msg.phi, msg.uncertainty, may_ask, msg.success)
        self._dirty = True
        if self.tensorboard is not None:
            seen = {"episode/uncertainty": msg.uncertainty, "query/threshold": decision.threshold}
            self.tensorboard.scalars(step, seen)
        if decision.threshold is not None:
            self.metrics.threshold.set(decision.threshold)
        if decision.feature is None or decision.query_id is None:
            return
        info = {
            # The learner's count when we have heard it; a lone actor's own count is the same.
            "env_step": step,
            "uncertainty": decision.feature_uncertainty,
            "threshold": decision.threshold,
            "trigger_uncertainty": msg.uncertainty,
            "actor_id": msg.actor_id,
            "episode_sent_at": msg.sent_at,  # the actor sends its summary as the episode ends
        }
        self._issue(decision.query_id, decision.feature, info)

    def _issue(self, query_id: str, feature: np.ndarray, info: dict[str, Any]) -> None:
        info = {**info, "issued_at": time.time()}
        sends = self.dispatcher.on_query(query_id, feature, self.clock(), info)
        self.metrics.issued.inc()
        log.info("query %s for %s", query_id, np.round(feature, 3).tolist())
        self._save(force=True)  # before the request leaves: a restart must not reuse the id
        self._publish(sends)

    def _on_ack(self, ack: DemoAck, now: float) -> None:
        result = self.dispatcher.on_ack(ack.query_id, ack.stored, now)
        self.metrics.acks.labels(result.outcome).inc()
        if result.outcome == "answered":
            record = self.dispatcher.answered[ack.query_id]
            self.metrics.answered.inc()
            self.metrics.latency.observe(record.latency)
            log.info(
                "query %s answered after %d attempt(s) in %.2f s",
                ack.query_id,
                record.attempts,
                record.latency,
            )
            self._save(force=True)
        elif result.outcome == "refused":
            log.warning("the learner refused a demo for %s; the timeout will resend", ack.query_id)
        self._publish(result.sends)

    def _on_return(self, msg: DemoReturn, now: float) -> None:
        entry = self.dispatcher.pending.get(msg.query_id)
        if entry is None or entry.worker != msg.worker_id:
            self.metrics.returns.labels("stale").inc()
            log.info("%s gave back %s, which it no longer held", msg.worker_id, msg.query_id)
            return
        self.metrics.returns.labels("resent").inc()
        log.info("%s gave back %s (%s)", msg.worker_id, msg.query_id, msg.reason)
        sends = self.dispatcher.on_return(msg.query_id, msg.worker_id, now)
        self._save(force=True)
        self._publish(sends)

    # ----------------------------------------------------------------- outputs

    def _publish_status(self, now: float) -> None:
        if self._status_out is None or now - self._status_at < STATUS_EVERY:
            return
        self._status_at = now
        rule: dict[str, Any] = self.rule.state() if self.rule is not None else {}
        threshold = rule.get("threshold")
        d = self.dispatcher
        held = d.holdings(now)[: DIMENSIONS["Q"][1]]
        try:
            self._status_out.send(
                BrokerStatus(
                    history=np.asarray(rule.get("features", []), np.float32).reshape(-1, OBS_DIM),
                    uncertainties=np.asarray(rule.get("uncertainties", []), np.float32),
                    threshold=-1.0 if threshold is None else float(threshold),
                    answered=len(d.answered),
                    pending=len(d.pending),
                    budget=d.budget,
                    demonstrators=len(d.workers),
                    held_queries=[h.query_id for h in held],
                    held_by=[h.worker_id or "" for h in held],
                    held_seconds=np.array(
                        [-1.0 if h.held_seconds is None else h.held_seconds for h in held],
                        np.float32,
                    ),
                    pending_seconds=np.array([h.pending_seconds for h in held], np.float32),
                    attempts=np.array([h.attempts for h in held], np.float32),
                )
            )
        except Exception:  # a status is a nicety: never let it stop the broker
            log.exception("could not publish the broker status")

    def _publish(self, sends: list[Send]) -> None:
        if sends:  # who holds which query changed: the snapshot says so within a second
            self._dirty = True
        for send in sends:
            if send.reason != "new":
                self.metrics.resends.labels(send.reason).inc()
                log.info(
                    "resending %s to %s (attempt %d, %s)",
                    send.query_id,
                    send.worker_id,
                    send.attempt,
                    send.reason,
                )
            request = DemoRequest(
                query_id=send.query_id,
                feature=send.feature,
                attempt=send.attempt,
                issued_at=float(send.info.get("issued_at", time.time())),
                deadline=time.time() + send.timeout,
                env_step=int(send.info.get("env_step") or 0),
            )
            try:
                self._request_publisher(send.worker_id).send(request)
            except Exception:  # the request stays pending: its timeout sends it again
                log.exception("could not send %s to %s", send.query_id, send.worker_id)

    def _request_publisher(self, worker_id: str) -> Publisher:
        pub = self._requests.get(worker_id)
        if pub is None:
            key = self.runtime.keys.demo_request(worker_id)
            pub = self._requests[worker_id] = self.runtime.publisher(key, reliable=True)
            # A worker subscribes before it shows its token, so this is quick; a put before
            # the route is known would reach no one and wait for the timeout.
            if not pub.wait_matching(2.0):
                log.warning("no subscriber matches %s yet; sending anyway", key)
        return pub

    def _write_row(self, record: Answered) -> None:
        info = record.info
        row = QueryRow.at(
            record.query_id,
            record.feature,
            info.get("env_step"),
            uncertainty=info.get("uncertainty"),
            threshold=info.get("threshold"),
            trigger_uncertainty=info.get("trigger_uncertainty"),
            demo_length=record.demo_length,
            worker_id=record.worker_id,
            attempts=record.attempts,
            latency_seconds=record.latency,
            episode_to_demo_seconds=_episode_to_demo(info, record.latency),
        )
        self.run.add_query(row)

    def _update_gauges(self) -> None:
        d = self.dispatcher
        self.metrics.remaining.set(d.remaining)
        self.metrics.pending.set(len(d.pending))
        self.metrics.queued.set(len(d.queue))
        self.metrics.alive.set(len(d.workers))

    # ----------------------------------------------------------------- the snapshot

    def state(self) -> dict[str, Any]:
        rule = self.rule.state() if self.rule is not None else None
        return {
            "run": self.runtime.keys.run,
            "task": self.config.task,
            "method": self.config.method,
            "episodes": self.episodes,
            "learner_env_step": self.learner_step,
            "rule": rule,
            **self.dispatcher.snapshot(),
            "holdings": [asdict(h) for h in self.dispatcher.holdings(self.clock())],
            "updated_at": time.time(),
        }

    def _save(self, force: bool = False) -> None:
        now = self.clock()
        if force or (self._dirty and now - self._saved_at >= 1.0):
            self.run.write_json(STATE_FILE, self.state())
            self._dirty, self._saved_at = False, now

    def _restore(self) -> bool:
        path = self.run.path / STATE_FILE
        if not path.is_file():
            return False
        state = self.run.read_json(STATE_FILE)
        if (state.get("task"), state.get("method")) != (self.config.task, self.config.method):
            raise ValueError(
                f"{path} is from a {state.get('method')} run on {state.get('task')}, "
                f"not {self.config.method} on {self.config.task}"
            )
        self.dispatcher.restore(state, self.clock())
        self.episodes = int(state.get("episodes", 0))
        self.learner_step = state.get("learner_env_step")
        rule_state = state.get("rule")
        if self.rule is not None and rule_state:
            issued = [*self.dispatcher.pending, *self.dispatcher.answered]
            spent = sum(1 for ident in issued if not ident.startswith("u"))  # the rule's own
            self.rule.restore({**rule_state, "used": max(int(rule_state["used"]), spent)})
        log.info(
            "restored %s: %d answered, %d pending",
            path,
            len(self.dispatcher.answered),
            len(self.dispatcher.pending),
        )
        return True


def run_broker(
    options: ServiceOptions,
    config: TrainConfig,
    run_dir: Path,
    request_timeout: float = 30.0,
    *,
    tick: float = 0.1,
    record_grace: float = 5.0,
    human_timeout: float | None = None,
    fallback_after: float | None = None,
) -> None:
    """Run the query broker of ``options.run`` until SIGTERM or SIGINT.

    ``human_timeout`` is the seconds a teaching station (a person) has before a request is
    re-sent; ``fallback_after`` (mixed runs) lets planners take a query only once it has
    waited that long for a person.
    """
    with ServiceRuntime(options, role="broker", ident="0") as runtime:
        broker = Broker(
            runtime,
            config,
            run_dir,
            request_timeout,
            record_grace,
            human_timeout=human_timeout,
            fallback_after=fallback_after,
        )
        broker.start()
        try:
            broker.serve(tick)
        finally:
            broker.close()


def _episode_to_demo(info: dict[str, Any], latency: float | None) -> float | None:
    """Seconds from the uncertain episode's end to its demo being stored (acked)."""
    if latency is None or "episode_sent_at" not in info or "issued_at" not in info:
        return None
    return float(info["issued_at"]) - float(info["episode_sent_at"]) + latency
